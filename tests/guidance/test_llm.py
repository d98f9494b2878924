import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from sb3_guider.guidance import Label, LabelFailure, LabelStore, Snapshot, Teacher, label_snapshots
from sb3_guider.guidance.llm import DEFAULT_PROMPT, LLMConfig, LLMTeacher, PromptTemplate, parse_reply

GOOD = "The goal is ahead and slightly left; nothing blocks the way.\nSo accelerate.\nFINAL ANSWER: action=7 confidence=0.8"


class ChatServer:
    """A loopback chat-completions server; ``script(request, n)`` returns ``(status, content or None, delay)``."""

    def __init__(self, script):
        self.script = script
        self.requests = []
        self.lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with outer.lock:
                    outer.requests.append((self.path, body, self.headers.get("Authorization")))
                    n = len(outer.requests)
                status, content, delay = outer.script(body, n)
                if delay:
                    time.sleep(delay)
                if status != 200:
                    payload = json.dumps({"error": {"message": "boom", "type": "server_error"}}).encode()
                else:
                    payload = json.dumps(
                        {
                            "id": f"chatcmpl-{n}",
                            "object": "chat.completion",
                            "created": 0,
                            "model": body["model"],
                            "choices": [
                                {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}
                            ],
                            "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
                        }
                    ).encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(payload)))
                    self.end_headers()
                    self.wfile.write(payload)
                except (BrokenPipeError, ConnectionResetError):  # the client gave up (timeout test)
                    pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def url(self):
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def _teacher(url, monkeypatch, **kwargs):
    monkeypatch.setenv("GUIDER_TEST_KEY", "sk-test")
    defaults = dict(model="test-model", base_url=url, api_key_env="GUIDER_TEST_KEY", n_samples=1, timeout=2.0, backoff=0.01)
    defaults.update(kwargs)
    return LLMTeacher(LLMConfig(**defaults))


def _snaps(n=2):
    out = []
    for i in range(n):
        obs = np.zeros(39, dtype=np.float32)
        obs[0:4] = [20.0 + i, 3.0, 1.0, 0.0]
        obs[4:7] = [6.0, -2.0, 1.0]
        out.append(Snapshot(obs, "maritime"))
    return out


def test_parse_reply_is_strict():
    assert parse_reply(GOOD) == (7, 0.8, "The goal is ahead and slightly left; nothing blocks the way.\nSo accelerate.")
    assert parse_reply("FINAL ANSWER: action=0 confidence=1") == (0, 1.0, "")
    for bad in [
        None,
        "",
        "I think action 7.",
        "FINAL ANSWER: action=9 confidence=0.5",
        "FINAL ANSWER: action=7 confidence=1.5",
        "FINAL ANSWER: action=7",
        GOOD + "\nHope this helps!",
        "final answer: action=7 confidence=0.8",
        "FINAL ANSWER: action=7 confidence=0.8 or maybe 8",
    ]:
        assert parse_reply(bad) is None, bad


def test_prompt_template_is_versioned():
    template = PromptTemplate.from_file(DEFAULT_PROMPT)
    assert template.version == "navigation-v1"
    assert "$goal_x" in template.user and "FINAL ANSWER: action=" in template.user


def test_good_replies_and_prompt(monkeypatch):
    with ChatServer(lambda body, n: (200, GOOD, 0)) as server:
        teacher = _teacher(server.url, monkeypatch, confidence="stated")
        assert isinstance(teacher, Teacher)
        labels = teacher.label(_snaps(2))
    assert labels == [Label(7, 0.8, GOOD.rsplit("\n", 1)[0])] * 2
    path, body, auth = server.requests[0]
    assert path == "/v1/chat/completions" and auth == "Bearer sk-test"
    assert body["model"] == "test-model"
    users = sorted(req[1]["messages"][1]["content"] for req in server.requests)  # concurrent: any order
    user = users[0]
    assert len(users) == 2 and "x=21.0, y=3.0" in users[1]
    assert "y points to the robot's LEFT" in user
    assert "x=20.0, y=3.0" in user and "to the LEFT" in user  # goal
    assert "x=6.0, y=-2.0" in user and "to the RIGHT" in user  # obstacle


def test_self_consistency_vote(monkeypatch):
    replies = {1: 7, 2: 7, 3: 5, 4: 7}  # 4 samples: three 7s, one 5 ; the 5th is malformed

    def script(body, n):
        with_index = replies.get(n)
        return 200, (f"reasoning\nFINAL ANSWER: action={with_index} confidence=0.9" if with_index else "no idea"), 0

    with ChatServer(script) as server:
        teacher = _teacher(server.url, monkeypatch, n_samples=5, concurrency=1, confidence="vote")
        (label,) = teacher.label(_snaps(1))
    assert isinstance(label, Label)
    assert label.action == 7 and label.confidence == pytest.approx(3 / 5)
    assert teacher.identity.startswith("llm:test-model:navigation-v1-") and "votex5" in teacher.identity


def test_malformed_reply_is_a_failure(monkeypatch, tmp_path):
    with ChatServer(lambda body, n: (200, "Turn left, I guess. Action 8!", 0)) as server:
        teacher = _teacher(server.url, monkeypatch)
        stats = label_snapshots(teacher, _snaps(3), tmp_path / "l.sqlite", progress=False)
    assert stats == {"labelled": 0, "failed": 3, "skipped": 0}
    assert len(server.requests) == 3  # a bad parse is not retried
    with LabelStore(tmp_path / "l.sqlite") as store:
        errors = list(store.failures(teacher.identity))
    assert errors[0][1] == "unparseable reply" and "Action 8!" in errors[0][2]


def test_timeout_is_retried_then_fails(monkeypatch):
    with ChatServer(lambda body, n: (200, GOOD, 1.0)) as server:
        teacher = _teacher(server.url, monkeypatch, timeout=0.2, max_retries=1)
        start = time.perf_counter()
        (result,) = teacher.label(_snaps(1))
    assert isinstance(result, LabelFailure) and result.error.startswith("timeout")
    assert len(server.requests) == 2
    assert time.perf_counter() - start < 3.0


def test_server_error_retried_with_backoff(monkeypatch):
    with ChatServer(lambda body, n: (500, None, 0) if n <= 2 else (200, GOOD, 0)) as server:
        teacher = _teacher(server.url, monkeypatch, max_retries=3, confidence="stated")
        (label,) = teacher.label(_snaps(1))
    assert label == Label(7, 0.8, GOOD.rsplit("\n", 1)[0])
    assert len(server.requests) == 3
    with ChatServer(lambda body, n: (503, None, 0)) as server:
        (failure,) = _teacher(server.url, monkeypatch, max_retries=2).label(_snaps(1))
    assert isinstance(failure, LabelFailure) and "InternalServerError" in failure.error and len(server.requests) == 3
    with ChatServer(lambda body, n: (400, None, 0)) as server:  # a client error is not retried
        (failure,) = _teacher(server.url, monkeypatch, max_retries=2).label(_snaps(1))
    assert isinstance(failure, LabelFailure) and len(server.requests) == 1


def _dead_url():
    import socket

    with socket.socket() as sock:  # a port that was free a moment ago: nothing listens there
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    return f"http://127.0.0.1:{port}/v1"


def test_an_endpoint_where_nothing_listens_is_fatal_at_the_first_request(monkeypatch):
    from sb3_guider.common.llm import LLMEndpointError

    url = _dead_url()
    teacher = _teacher(url, monkeypatch, max_retries=1, n_samples=5)
    with pytest.raises(LLMEndpointError, match=f"cannot reach the LLM endpoint {url} .*Connect.*after 2 attempts"):
        teacher.label(_snaps(10))


def test_once_the_endpoint_answered_a_connection_error_is_a_failure_of_that_snapshot(monkeypatch):
    with ChatServer(lambda body, n: (200, GOOD, 0)) as server:
        teacher = _teacher(server.url, monkeypatch, max_retries=0)
        (label,) = teacher.label(_snaps(1))
    assert isinstance(label, Label)
    (failure,) = teacher.label(_snaps(1))  # the server is gone now
    assert isinstance(failure, LabelFailure) and failure.error.startswith("APIConnectionError")
