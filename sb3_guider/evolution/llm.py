"""The LLM operator: seed generation, semantic crossover and semantic mutation through a chat-completions API.

Any OpenAI-compatible server works (``base_url``). Prompts are ``string.Template`` files of a versioned folder
(``zoo_configs/evolution/prompts/v1``); the version is recorded with every offspring. A reply's program is the
first fenced code block that defines ``risk_alpha``; a reply without one, or a request that still fails after the
client's retries (:class:`~sb3_guider.common.llm.ChatEndpoint`), gives an
:class:`~sb3_guider.evolution.operators.OperatorResult` with ``source=None`` and the reason: a failure is recorded,
never replaced by a guessed program. An endpoint where nothing listens stops the run
(:class:`~sb3_guider.common.llm.LLMEndpointError`). Broken code is
returned as it is and rejected by the validation gate, so it counts among the discarded programs.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from string import Template
from typing import Any

import numpy as np

from sb3_guider.common.llm import ChatEndpoint
from sb3_guider.common.resources import shipped
from sb3_guider.evolution.operators import OperatorResult, Parent, load_seed_library
from sb3_guider.evolution.restricted import FUNCTION_NAME

#: The shipped prompt folders.
PROMPT_ROOT = shipped("evolution", "prompts")
_TEMPLATES = ("system", "seed", "crossover", "mutation")
_BLOCK = re.compile(r"```[ \t]*(?:python|py)?[ \t]*\n(.*?)```", re.DOTALL | re.IGNORECASE)
#: Ideas handed to seed prompts in turn, so seeds differ.
SEED_IDEAS = (
    "distance to the nearest hazard, like Ada-IQN",
    "time to collision from relative velocities",
    "head-on heading checks of robots ahead",
    "caution that decays as the goal gets closer",
    "multistep forward prediction of every perceived object",
    "rule-based overrides that force alpha = 0 when a collision is imminent",
)


def extract_code(reply: str) -> str | None:
    """
    The program of a reply: the first fenced block defining ``risk_alpha`` (or the whole reply if it is bare code).

    :param reply: The assistant's message.
    :return: The code, or ``None`` when the reply holds none.
    """
    for block in _BLOCK.findall(reply or ""):
        if f"def {FUNCTION_NAME}" in block:
            return block.strip() + "\n"
    stripped = (reply or "").strip()
    if stripped.startswith(f"def {FUNCTION_NAME}"):
        return stripped + "\n"
    return None


class LLMOperator:
    """
    Semantic variation by an LLM behind an OpenAI-compatible chat-completions endpoint.

    :param model: Model name sent to the server.
    :param base_url: API root (``http://host:port/v1``); ``None``: the client's default.
    :param api_key: API key (``None``: the client reads ``OPENAI_API_KEY``).
    :param world: ``"maritime"`` or ``"terrestrial"`` (named in the prompts).
    :param prompt_dir: Folder of the templates (``system.txt``, ``seed.txt``, ``crossover.txt``, ``mutation.txt``).
    :param temperature: Sampling temperature.
    :param timeout: Seconds per request.
    :param max_retries: Retries after a timeout, connection error, 408, 409, 429 or 5xx (the ``openai`` client's, with
        its exponential backoff).
    :param backoff: Unused: the ``openai`` client's backoff applies (kept so that existing callers still work).
    :param client: A ready ``openai.OpenAI``-like client (custom transports); otherwise one is built.
    """

    name = "llm"

    def __init__(
        self,
        model: str = "gpt-4o-mini",
        base_url: str | None = None,
        api_key: str | None = None,
        world: str = "maritime",
        prompt_dir: str | Path = PROMPT_ROOT / "v1",
        temperature: float = 0.8,
        timeout: float = 60.0,
        max_retries: int = 3,
        backoff: float = 1.0,
        client: Any = None,
    ) -> None:
        self.prompt_dir = Path(prompt_dir)
        self.templates = {name: Template((self.prompt_dir / f"{name}.txt").read_text()) for name in _TEMPLATES}
        self.prompt_version = self.prompt_dir.name
        self.model = model
        self.world = world
        self.temperature = temperature
        self.endpoint = ChatEndpoint(model, base_url, api_key, timeout, max_retries, client)

    def _ask(self, kind: str, prompt: str) -> OperatorResult:
        detail: dict[str, Any] = {"kind": f"llm:{kind}", "prompt_version": self.prompt_version}
        messages = [
            {"role": "system", "content": self.templates["system"].substitute()},
            {"role": "user", "content": prompt},
        ]
        reply, error = self.endpoint.complete(messages, temperature=self.temperature)
        if reply is None:
            return OperatorResult(None, f"the API failed: {error}", {**detail, "error": error})
        code = extract_code(reply)
        if code is None:
            return OperatorResult(None, "the reply holds no risk_alpha code block", {**detail, "reply": reply[:500]})
        return OperatorResult(code, detail=detail)

    @staticmethod
    def _summary(parent: Parent) -> str:
        return json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in parent.summary.items()})

    def seed(self, n: int, rng: np.random.Generator) -> list[OperatorResult]:
        """``n`` seed programs, each prompted with another idea and the shipped library as examples to differ from."""
        examples = "\n\n".join(f"```python\n{source.strip()}\n```" for _, source in load_seed_library()[:2])
        results = []
        for i in range(n):
            idea = SEED_IDEAS[i % len(SEED_IDEAS)]
            prompt = self.templates["seed"].substitute(world=self.world, idea=idea, examples=examples)
            result = self._ask("seed", prompt)
            results.append(OperatorResult(result.source, result.error, {**result.detail, "idea": idea}))
        return results

    def crossover(self, first: Parent, second: Parent, rng: np.random.Generator) -> OperatorResult:
        """Semantic crossover from both parents' code and performance summaries."""
        prompt = self.templates["crossover"].substitute(
            world=self.world,
            code_a=first.source.strip(),
            code_b=second.source.strip(),
            summary_a=self._summary(first),
            summary_b=self._summary(second),
        )
        return self._ask("crossover", prompt)

    def mutate(self, parent: Parent, rng: np.random.Generator, instruction: str | None = None) -> OperatorResult:
        """Semantic mutation of one parent following ``instruction``."""
        instruction = instruction or "make a small improvement"
        prompt = self.templates["mutation"].substitute(
            world=self.world, code=parent.source.strip(), summary=self._summary(parent), instruction=instruction
        )
        result = self._ask("mutation", prompt)
        return OperatorResult(result.source, result.error, {**result.detail, "instruction": instruction})
