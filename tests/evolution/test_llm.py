"""The LLM operator against a loopback chat-completions server: good replies, no code, broken code, failures."""

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from sb3_guider.evolution import (
    CachedValidator,
    EvolutionConfig,
    LLMOperator,
    Parent,
    SandboxLimits,
    extract_code,
    run_evolution,
)
from sb3_guider.evolution.toy_fitness import ToyFitness

GOOD = "Here you go:\n```python\ndef risk_alpha(s) -> float:\n    return max(0.0, min(1.0, s.min_clearance / {k}))\n```\n"
BROKEN = "```python\ndef risk_alpha(s) -> float:\n    return max(0.0, min(1.0, s.min_clearance /\n```"
NO_CODE = "I would suggest using the time to collision."


class Server:
    """Replies with the scripted actions in order (the last one repeats): reply text, 'error' (HTTP 500), 'hang'."""

    def __init__(self, script):
        self.script = list(script)
        self.requests = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                server.requests.append((self.path, body))
                action = server.script.pop(0) if len(server.script) > 1 else server.script[0]
                if action == "hang":
                    time.sleep(1.5)
                    action = "error"
                if action == "error":
                    self.send_response(500)
                    self.send_header("Content-Type", "application/json")
                    self.end_headers()
                    self.wfile.write(b'{"error": {"message": "boom", "type": "server_error"}}')
                    return
                reply = {
                    "id": "chatcmpl-1",
                    "object": "chat.completion",
                    "created": 0,
                    "model": body["model"],
                    "choices": [{"index": 0, "message": {"role": "assistant", "content": action}, "finish_reason": "stop"}],
                    "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
                }
                data = json.dumps(reply).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def operator(self, max_retries=0, **kwargs):
        url = f"http://127.0.0.1:{self.httpd.server_port}/v1"
        return LLMOperator(model="test-model", base_url=url, api_key="test", timeout=0.5, max_retries=max_retries, **kwargs)

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server(request):
    instance = Server(request.param)
    yield instance
    instance.close()


RNG = np.random.default_rng(0)
PARENT = Parent(GOOD.format(k=10.0).split("```python\n")[1].split("```")[0], {"fitness": 0.1, "tsr": 0.5})


@pytest.mark.parametrize("server", [[GOOD.format(k=5.0)]], indirect=True)
def test_good_reply(server):
    result = server.operator().mutate(PARENT, RNG, "increase caution near fast head-on obstacles")
    assert result.error is None
    assert "s.min_clearance / 5.0" in result.source
    assert result.detail["prompt_version"] == "v1" and len(server.requests) == 1
    path, body = server.requests[0]
    assert path == "/v1/chat/completions"
    assert body["model"] == "test-model"
    prompt = body["messages"][1]["content"]
    assert "increase caution near fast head-on obstacles" in prompt and "s.min_clearance / 10.0" in prompt
    crossed = server.operator().crossover(PARENT, PARENT, RNG)
    assert crossed.source is not None and '"tsr": 0.5' in server.requests[1][1]["messages"][1]["content"]


@pytest.mark.parametrize("server", [[NO_CODE]], indirect=True)
def test_reply_without_code_is_a_recorded_failure(server):
    result = server.operator().mutate(PARENT, RNG)
    assert result.source is None and "no risk_alpha code" in result.error


@pytest.mark.parametrize("server", [["error", "error", GOOD.format(k=3.0)]], indirect=True)
def test_server_errors_are_retried(server):
    result = server.operator(max_retries=2).mutate(PARENT, RNG)  # the openai client's retries, with its backoff
    assert result.source is not None and "s.min_clearance / 3.0" in result.source and len(server.requests) == 3


@pytest.mark.parametrize("server", [["hang", "error"]], indirect=True)
def test_timeouts_then_recorded_failure_never_a_guess(server):
    result = server.operator(max_retries=1).mutate(PARENT, RNG)
    assert result.source is None and "the API failed" in result.error and "after 2 attempts" in result.error
    assert len(server.requests) == 2 and "500" in result.detail["error"]


def test_extract_code():
    assert extract_code(NO_CODE) is None
    assert extract_code(GOOD.format(k=1)).startswith("def risk_alpha")
    assert extract_code("def risk_alpha(s):\n    return 1.0") is not None
    assert extract_code("```\nx = 1\n```\n```py\ndef risk_alpha(s):\n    return 0.2\n```").endswith("return 0.2\n")


@pytest.mark.parametrize(
    "server",
    [[GOOD.format(k=2.0), BROKEN, NO_CODE, GOOD.format(k=4.0), GOOD.format(k=6.0), GOOD.format(k=8.0)]],
    indirect=True,
)
def test_ga_with_llm_operator(server, tmp_path):
    config = EvolutionConfig(population=3, generations=2, seed=0, crossover_p=1.0, mutation_p=0.0)
    validator = CachedValidator(SandboxLimits(n_situations=30))
    result = run_evolution(config, server.operator(), ToyFitness(), out=tmp_path, validator=validator)
    first = result.generations[0]
    assert len(first.population) == 3
    assert [d.validation.rule for d in first.discarded] == ["syntax"]  # the broken reply: discarded, counted
    assert len(first.failures) == 1 and "no risk_alpha code" in first.failures[0]["error"]  # the empty one
    assert result.discarded_share() > 0


def test_an_endpoint_where_nothing_listens_stops_the_run():
    import socket

    from sb3_guider.common.llm import LLMEndpointError

    with socket.socket() as probe:  # a port where nothing listens
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    operator = LLMOperator(model="m", base_url=f"http://127.0.0.1:{port}/v1", api_key="k", timeout=0.5, max_retries=0)
    with pytest.raises(LLMEndpointError, match=f"cannot reach the LLM endpoint http://127.0.0.1:{port}/v1"):
        operator.mutate(PARENT, RNG)
