"""``LLMTeacher``: labels snapshots through an OpenAI-compatible chat-completions endpoint.

Works with OpenAI, Ollama (``http://localhost:11434/v1``), vLLM and the llama.cpp server: only ``base_url``, ``model``
and the environment variable holding the API key change. The prompt is a versioned template file
(``zoo_configs/guidance/prompts/navigation_v1.txt`` by default) rendered from the snapshot's decoded situation, in the
robot frame with y to the LEFT. The reply must end with the strict line
``FINAL ANSWER: action=<0-8> confidence=<0..1>``; anything else is recorded as a failure, never guessed.

Confidence: ``"vote"`` (self-consistency) asks ``n_samples`` independent completions and uses the share of *all*
requested samples that voted for the winning action (failed samples count against it); ``"stated"`` uses the model's
stated confidence (averaged over the winning votes when ``n_samples > 1``).

Requests go through :class:`~sb3_guider.common.llm.ChatEndpoint` (the ``openai`` client's retries). An endpoint where
nothing listens is fatal (:class:`~sb3_guider.common.llm.LLMEndpointError`) instead of recording every snapshot as a
failure; once it has answered, errors are recorded per snapshot.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import string
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from guider_envs import MARITIME_PHYSICS, PhysicsConfig, decode_situation
from sb3_guider.common.llm import ChatEndpoint
from sb3_guider.common.resources import shipped
from sb3_guider.guidance.teacher import Label, LabelFailure, action_name

if TYPE_CHECKING:
    from sb3_guider.guidance.snapshots import Snapshot

#: The shipped prompt template (repository checkout layout).
DEFAULT_PROMPT = shipped("guidance", "prompts", "navigation_v1.txt")
FINAL_LINE = re.compile(r"FINAL ANSWER: action=([0-8]) confidence=((?:0|1)(?:\.\d+)?|\.\d+)")


@dataclass(frozen=True)
class PromptTemplate:
    """
    A versioned prompt: ``version: <name>`` on the first line, then ``--- system ---`` and ``--- user ---`` sections
    with ``$placeholders`` (:class:`string.Template`).

    :param version: The template's version name.
    :param system: System message template.
    :param user: User message template.
    :param digest: SHA-1 of the file text (part of the teacher identity: editing the file changes it).
    """

    version: str
    system: str
    user: str
    digest: str

    @classmethod
    def from_file(cls, path: str | Path) -> PromptTemplate:
        """Read and check a template file."""
        text = Path(path).read_text(encoding="utf-8")
        first, _, rest = text.partition("\n")
        if not first.startswith("version:"):
            raise ValueError(f"{path}: the first line must be 'version: <name>'")
        if "--- system ---" not in rest or "--- user ---" not in rest:
            raise ValueError(f"{path}: needs '--- system ---' and '--- user ---' sections")
        system = rest.split("--- system ---", 1)[1].split("--- user ---", 1)[0].strip()
        user = rest.split("--- user ---", 1)[1].strip()
        return cls(first.split(":", 1)[1].strip(), system, user, hashlib.sha1(text.encode()).hexdigest()[:10])

    def render(self, values: dict[str, str]) -> list[dict[str, str]]:
        """Chat messages for one snapshot (``KeyError`` names a missing placeholder)."""
        return [
            {"role": "system", "content": string.Template(self.system).substitute(values)},
            {"role": "user", "content": string.Template(self.user).substitute(values)},
        ]


def _side(y: float, x: float) -> str:
    bearing = math.degrees(math.atan2(y, x))
    if abs(bearing) < 5:
        return "dead ahead"
    where = "LEFT" if bearing > 0 else "RIGHT"
    return f"to the {where}" + (" and behind" if abs(bearing) > 90 else "")


def situation_values(obs: Any, world: str = "maritime", physics: PhysicsConfig = MARITIME_PHYSICS) -> dict[str, str]:
    """The placeholder values of the prompt for one observation (robot frame, y LEFT)."""
    s = decode_situation(obs, physics)
    obstacles = [
        f"- obstacle {i + 1}: x={o.x:.1f}, y={o.y:.1f}, radius {o.radius:.1f}, distance {o.distance:.1f}, "
        f"bearing {math.degrees(math.atan2(o.y, o.x)):+.0f} deg ({_side(o.y, o.x)}), clearance {o.clearance:.1f}"
        for i, o in enumerate(s.obstacles)
    ]
    robots = [
        f"- robot {i + 1}: x={r.x:.1f}, y={r.y:.1f}, velocity vx={r.vx:+.2f}, vy={r.vy:+.2f}, distance {r.distance:.1f}, "
        f"bearing {math.degrees(math.atan2(r.y, r.x)):+.0f} deg ({_side(r.y, r.x)}), clearance {r.clearance:.1f}"
        for i, r in enumerate(s.robots)
    ]
    maritime = world == "maritime"
    return {
        "vehicle": "surface vessels" if maritime else "ground robots",
        "map_size": "50",
        "world_description": (
            "maritime: unknown ocean currents (vortices) push the boat; the velocity below is over ground and includes "
            "the current; the hull has drag, so speed decays without throttle"
            if maritime
            else "terrestrial: no currents, no drag"
        ),
        "period": f"{physics.decision_period:g}",
        "robot_radius": f"{physics.robot_radius:g}",
        "goal_radius": f"{physics.goal_radius:g}",
        "max_speed": f"{physics.max_speed:g}",
        "goal_x": f"{s.goal_x:.1f}",
        "goal_y": f"{s.goal_y:.1f}",
        "goal_distance": f"{s.goal_distance:.1f}",
        "goal_bearing": f"{math.degrees(math.atan2(s.goal_y, s.goal_x)):+.0f}",
        "goal_side": _side(s.goal_y, s.goal_x),
        "vx": f"{s.vx:+.2f}",
        "vy": f"{s.vy:+.2f}",
        "speed": f"{s.speed:.2f}",
        "drift_note": f" (sideways drift {s.vy:+.2f} m/s from the current)" if maritime and abs(s.vy) > 0.05 else "",
        "obstacles": "\n".join(obstacles) if obstacles else "- none within sensor range (15 m)",
        "robots": "\n".join(robots) if robots else "- none within sensor range (15 m)",
        "actions": "\n".join(f"- {a}: {action_name(a)}" for a in range(9)),
    }


def parse_reply(text: str | None) -> tuple[int, float, str] | None:
    """
    Strictly parse a reply: its last non-empty line must be the final-answer line.

    :return: ``(action, stated confidence, reasoning before the final line)`` or ``None``.
    """
    if not text:
        return None
    lines = [line.strip() for line in text.strip().splitlines()]
    match = FINAL_LINE.fullmatch(lines[-1]) if lines else None
    if match is None:
        return None
    confidence = float(match.group(2))
    if not 0.0 <= confidence <= 1.0:
        return None
    return int(match.group(1)), confidence, "\n".join(lines[:-1]).strip()


@dataclass(frozen=True)
class LLMConfig:
    """
    Endpoint, sampling and robustness settings of :class:`LLMTeacher`.

    :param model: Model name on the endpoint (``"gpt-4o-mini"``, ``"qwen2.5:7b"``...).
    :param base_url: OpenAI-compatible base URL (``None``: the ``openai`` default, api.openai.com).
    :param api_key_env: Environment variable with the API key (local servers accept any value).
    :param prompt_path: Template file (default: the shipped ``navigation_v1.txt``).
    :param confidence: ``"vote"`` (self-consistency) or ``"stated"``.
    :param n_samples: Completions per snapshot.
    :param temperature: Sampling temperature.
    :param max_tokens: Completion length cap.
    :param timeout: Per-request timeout (s).
    :param max_retries: Retries of a request after a timeout, connection error, 408, 409, 429 or 5xx: the ``openai``
        client's ``max_retries`` (its backoff: 0.5 s doubling up to 8 s with jitter, or the server's ``Retry-After``).
    :param backoff: Unused: the ``openai`` client's backoff applies (kept so that existing configs still load).
    :param concurrency: Requests in flight at once.
    """

    model: str = "gpt-4o-mini"
    base_url: str | None = None
    api_key_env: str = "OPENAI_API_KEY"
    prompt_path: str | None = None
    confidence: Literal["vote", "stated"] = "vote"
    n_samples: int = 5
    temperature: float = 0.7
    max_tokens: int = 768
    timeout: float = 120.0
    max_retries: int = 3
    backoff: float = 1.0
    concurrency: int = 4


class LLMTeacher:
    """
    A :class:`~sb3_guider.guidance.Teacher` backed by a chat-completions endpoint.

    :param config: Endpoint and sampling settings.
    :param physics: Physics described in the prompt (radii, period).
    :param client: An ``openai.OpenAI``-like client (tests, custom transports); built from ``config`` if ``None``.

    :raises LLMEndpointError: (from :meth:`label`) nothing answers at the endpoint.
    """

    def __init__(self, config: LLMConfig, physics: PhysicsConfig = MARITIME_PHYSICS, client: Any = None) -> None:
        if config.confidence not in ("vote", "stated"):
            raise ValueError(f"confidence must be 'vote' or 'stated', got {config.confidence!r}")
        if config.n_samples < 1 or config.concurrency < 1 or config.max_retries < 0:
            raise ValueError("n_samples and concurrency must be >= 1, max_retries >= 0")
        self.config = config
        self.physics = physics
        self.prompt = PromptTemplate.from_file(config.prompt_path or DEFAULT_PROMPT)
        self.endpoint = ChatEndpoint(
            config.model,
            config.base_url,
            os.environ.get(config.api_key_env),  # local servers ignore it
            config.timeout,
            config.max_retries,
            client,
        )

    @property
    def identity(self) -> str:
        """``llm:<model>:<prompt version>-<template digest>:<confidence mode>x<n>:T<temperature>``."""
        c = self.config
        return f"llm:{c.model}:{self.prompt.version}-{self.prompt.digest}:{c.confidence}x{c.n_samples}:T{c.temperature:g}"

    def _request(self, messages: list[dict[str, str]]) -> tuple[str | None, str]:
        """
        One completion (the endpoint's client retries). Returns ``(content, "")`` or ``(None, error)``.

        :raises LLMEndpointError: On a connection error before the endpoint ever answered.
        """
        c = self.config
        # n=1: Ollama and llama.cpp ignore n > 1, so self-consistency is n separate requests
        return self.endpoint.complete(messages, temperature=c.temperature, max_tokens=c.max_tokens, n=1)

    def _combine(self, replies: list[tuple[str | None, str]]) -> Label | LabelFailure:
        parsed = [parse_reply(text) for text, _ in replies]
        votes = [p for p in parsed if p is not None]
        raw = "\n<<<sample>>>\n".join(text if text is not None else f"[error] {err}" for text, err in replies)
        if not votes:
            errors = sorted({err for _, err in replies if err})
            return LabelFailure("; ".join(errors) if errors else "unparseable reply", raw)
        counts = Counter(p[0] for p in votes)
        top = max(counts.values())
        action = next(p[0] for p in votes if counts[p[0]] == top)  # ties: the earliest sample's action
        winners = [p for p in votes if p[0] == action]
        if self.config.confidence == "vote":
            confidence = top / len(replies)
        else:
            confidence = sum(p[1] for p in winners) / len(winners)
        return Label(action, float(confidence), winners[0][2])

    def label(self, snapshots: Sequence[Snapshot]) -> list[Label | LabelFailure]:
        """Label a batch; requests of all snapshots and samples run ``concurrency`` at a time."""
        messages = [self.prompt.render(situation_values(s.obs, s.world, self.physics)) for s in snapshots]
        n = self.config.n_samples
        with ThreadPoolExecutor(max_workers=self.config.concurrency) as pool:
            futures = [pool.submit(self._request, m) for m in messages for _ in range(n)]
            replies = [f.result() for f in futures]
        return [self._combine(replies[i * n : (i + 1) * n]) for i in range(len(snapshots))]
