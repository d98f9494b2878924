"""
Lin et al.'s IQN update, rebuilt from its description, as a baseline that the benchmarks time in the same run.

The reference code's own numbers on this machine (``shared/docs/reference_lin_stack.md`` §8c: 4.40 ms per
``Agent.train()`` call at batch 32, 3.85 ms per update on pre-built tensors) were measured once, on one hour; the
machine's speed moves by up to ±20 % between hours. :class:`ReferenceAgent` does what that document's §3 and §8c
say the reference's ``Agent.train()`` does, so that a ratio against it is a ratio measured in one run:

- the network of §3.1 as plain modules (three ``Linear + ReLU`` encoders 4 → 32, 15 → 120, 20 → 160, 64 cosine
  features ``cos(π i τ)``, ``Linear 64 → 312 + ReLU``, the Hadamard product, ``312 → 156 → 156 → 9``), whose
  forward draws its own fractions with ``th.rand``;
- replay: a ``deque`` of ``(state, action, reward, next_state, done)`` tuples, the states Python lists of 39 numbers
  (numpy float64 scalars where the reference's perception writes numpy values, Python floats in the zero padding),
  sampled with ``random.sample`` and turned into tensors with ``th.tensor`` of the lists;
- the update of §3.3: the target network's forward (with autograd on, detached after), the maximum over actions for
  every target fraction, ``r + γ (1 − done) max``, the online forward, the quantile Huber loss
  ``Σ_i mean_j |τ_i − 1{δ_ij < 0}| H_κ(δ_ij) / κ`` (κ = 1) averaged over the batch, backward, gradient-norm
  clipping at 0.5 and ``th.optim.Adam`` (lr 1e-4). Every operation of the formulas is done as written (the fractions
  are multiplied by α = 1, the loss divided by κ = 1), as a plain implementation of them does.

It is a stand-in for the timing, written from the description, not the reference code: ``python
benchmarks/reference_update.py`` prints its times next to the documented ones (calibration), and
``benchmarks/train_throughput.py`` times it beside IQN.

Usage: ``python benchmarks/reference_update.py [--updates 200] [--windows 5] [--threads 1]``
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import random  # noqa: E402
import time  # noqa: E402
from collections import deque  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from torch import nn  # noqa: E402

#: The reference's own numbers on this machine (reference_lin_stack.md §8c, one thread).
DOCUMENTED_TRAIN_CALL_MS_B32 = 4.40
DOCUMENTED_PURE_UPDATE_MS = {"32": 3.85, "64": 6.52, "256": 26.4}
N_TAU = 8  # N = N' (the reference's loss asserts 8 x 8 TD errors)
N_COS = 64
ENCODERS = ((4, 32), (15, 120), (20, 160))  # (observation part, features): self, static, dynamic
HIDDEN = 156
N_ACTIONS = 9
KAPPA = 1.0  # the Huber threshold

Batch = tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]


class ReferenceNetwork(nn.Module):
    """The IQN network of reference_lin_stack.md §3.1; ``forward(x, n_tau)`` -> ``(quantiles (B, n_tau, 9), taus)``."""

    def __init__(self) -> None:
        super().__init__()
        self.part_sizes = [size for size, _ in ENCODERS]
        self.encoders = nn.ModuleList(nn.Sequential(nn.Linear(size, width), nn.ReLU()) for size, width in ENCODERS)
        self.embedding_dim = sum(width for _, width in ENCODERS)  # 312
        self.register_buffer("pis", math.pi * th.arange(N_COS, dtype=th.float32).view(1, 1, N_COS))
        self.cos_embedding = nn.Linear(N_COS, self.embedding_dim)
        self.hidden = nn.Linear(self.embedding_dim, HIDDEN)
        self.hidden_2 = nn.Linear(HIDDEN, HIDDEN)
        self.output = nn.Linear(HIDDEN, N_ACTIONS)

    def forward(self, x: th.Tensor, n_tau: int = N_TAU, alpha: float = 1.0) -> tuple[th.Tensor, th.Tensor]:
        batch_size = x.shape[0]
        parts = x.split(self.part_sizes, dim=1)
        features = th.cat([encoder(part) for encoder, part in zip(self.encoders, parts, strict=True)], dim=1)
        taus = th.rand(batch_size, n_tau).unsqueeze(-1) * alpha  # (B, n_tau, 1): §3.2's τ' = α·τ, also at α = 1
        cos = th.cos(taus * self.pis).view(batch_size * n_tau, N_COS)
        tau_features = th.relu(self.cos_embedding(cos)).view(batch_size, n_tau, self.embedding_dim)
        hidden = (features.unsqueeze(1) * tau_features).view(batch_size * n_tau, self.embedding_dim)
        hidden = th.relu(self.hidden_2(th.relu(self.hidden(hidden))))
        return self.output(hidden).view(batch_size, n_tau, N_ACTIONS), taus


def _huber(td_errors: th.Tensor, kappa: float) -> th.Tensor:
    return th.where(td_errors.abs() <= kappa, 0.5 * td_errors.pow(2), kappa * (td_errors.abs() - 0.5 * kappa))


def _as_reference_state(observation: np.ndarray) -> list[Any]:
    """A 39-D observation as the reference stores it: a list, numpy scalars where non-zero, Python 0.0 padding."""
    return [np.float64(value) if value != 0.0 else 0.0 for value in observation.tolist()]


class ReferenceAgent:
    """
    The reference's agent for timing: replay deque, networks, Adam; :meth:`train` is one ``Agent.train()`` call.

    :param observations: ``(n, 39)`` observations, :param actions: ``(n,)``, :param rewards: ``(n,)``,
    :param next_observations: ``(n, 39)``, :param dones: ``(n,)`` — the transitions put into the replay deque
    :param seed: Seeds the networks' initialisation, the fractions and the sampling
    """

    def __init__(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        dones: np.ndarray,
        seed: int = 0,
        gamma: float = 0.99,
    ) -> None:
        if observations.ndim != 2 or observations.shape[1] != sum(self_size for self_size, _ in ENCODERS):
            raise ValueError(f"observations must be (n, 39), got {observations.shape}")
        th.manual_seed(seed)
        self.random = random.Random(seed)
        self.gamma = gamma
        self.local = ReferenceNetwork()
        self.target = ReferenceNetwork()
        self.target.load_state_dict(self.local.state_dict())
        self.optimizer = th.optim.Adam(self.local.parameters(), lr=1e-4)
        self.memory: deque[tuple[list[Any], int, float, list[Any], bool]] = deque(maxlen=1_000_000)
        for row in range(len(observations)):
            self.memory.append(
                (
                    _as_reference_state(observations[row]),
                    int(actions[row]),
                    float(rewards[row]),
                    _as_reference_state(next_observations[row]),
                    bool(dones[row]),
                )
            )

    def sample(self, batch_size: int) -> Batch:
        """``random.sample`` of the deque, columns gathered in lists, ``th.tensor`` of each list."""
        samples = self.random.sample(self.memory, k=batch_size)
        states, actions, rewards, next_states, dones = (list(column) for column in zip(*samples, strict=True))
        return (
            th.tensor(states).float(),
            th.tensor(actions).unsqueeze(-1),
            th.tensor(rewards).unsqueeze(-1).float(),
            th.tensor(next_states).float(),
            th.tensor(dones).unsqueeze(-1).float(),
        )

    def loss(
        self, states: th.Tensor, actions: th.Tensor, rewards: th.Tensor, next_states: th.Tensor, dones: th.Tensor
    ) -> th.Tensor:
        """The quantile Huber loss of a batch (§3.3), with the graph of the online network's forward."""
        batch_size = states.shape[0]
        next_quantiles, _ = self.target(next_states)  # (B, N', 9), autograd on, as in the reference
        next_max = next_quantiles.detach().max(2)[0].unsqueeze(1)  # (B, 1, N'): the max for every target fraction
        targets = rewards.unsqueeze(-1) + self.gamma * next_max * (1.0 - dones.unsqueeze(-1))  # (B, 1, N')
        quantiles, taus = self.local(states)  # (B, N, 9), (B, N, 1)
        current = quantiles.gather(2, actions.unsqueeze(-1).expand(batch_size, N_TAU, 1))  # (B, N, 1)
        td_errors = targets - current  # (B, N, N')
        quantile_loss = (taus - (td_errors.detach() < 0).float()).abs() * _huber(td_errors, KAPPA) / KAPPA
        return quantile_loss.sum(dim=1).mean(dim=1).mean()

    def update(
        self, states: th.Tensor, actions: th.Tensor, rewards: th.Tensor, next_states: th.Tensor, dones: th.Tensor
    ) -> float:
        """One gradient step on a batch (the "pure update on pre-built tensors" of §8c)."""
        self.optimizer.zero_grad()
        loss = self.loss(states, actions, rewards, next_states, dones)
        loss.backward()
        nn.utils.clip_grad_norm_(self.local.parameters(), 0.5)
        self.optimizer.step()
        return float(loss.detach())

    def train(self, batch_size: int = 32) -> float:
        """One ``Agent.train()`` call: sample, convert, update."""
        return self.update(*self.sample(batch_size))


class ReferenceTrainer:
    """:class:`ReferenceAgent` behind SB3's ``train(gradient_steps, batch_size)`` (one agent call per step)."""

    def __init__(self, agent: ReferenceAgent) -> None:
        self.agent = agent

    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        for _ in range(gradient_steps):
            self.agent.train(batch_size)


def _median_window_ms(step: Callable[[], object], n_updates: int, n_windows: int) -> float:
    """Median milliseconds of ``step()`` over ``n_windows`` windows of ``n_updates`` calls, after 10 warm-up calls."""
    for _ in range(10):
        step()
    windows = []
    for _ in range(n_windows):
        start = time.perf_counter()
        for _ in range(n_updates):
            step()
        windows.append(1000.0 * (time.perf_counter() - start) / n_updates)
    return float(np.median(windows))


def pure_update_ms(agent: ReferenceAgent, batch_size: int, n_updates: int, n_windows: int) -> float:
    """Median milliseconds of :meth:`ReferenceAgent.update` on one pre-built batch over ``n_windows`` windows."""
    batch = agent.sample(batch_size)
    return _median_window_ms(lambda: agent.update(*batch), n_updates, n_windows)


def train_call_ms(agent: ReferenceAgent, batch_size: int, n_updates: int, n_windows: int) -> float:
    """Median milliseconds of one :meth:`ReferenceAgent.train` call over ``n_windows`` windows."""
    return _median_window_ms(lambda: agent.train(batch_size), n_updates, n_windows)


def maritime_agent(n_transitions: int = 5000, seed: int = 0) -> ReferenceAgent:
    """A :class:`ReferenceAgent` holding ``n_transitions`` real Maritime transitions (random actions, 5 robots)."""
    from guider_envs import ScenarioConfig
    from sb3_guider import MultiRobotVecEnv

    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=5, n_obstacles=5, n_vortices=2), n_slots=10, seed=seed)
    rng = np.random.default_rng(seed)
    columns: dict[str, list[np.ndarray]] = {"obs": [], "actions": [], "rewards": [], "next_obs": [], "dones": []}
    observations = venv.reset()
    while sum(len(a) for a in columns["actions"]) < n_transitions:
        actions = rng.integers(N_ACTIONS, size=venv.num_envs)
        next_observations, rewards, dones, infos = venv.step(actions)
        active = np.array([info["active"] for info in infos])  # the robots that acted (not padding)
        final = np.array([info.get("terminal_observation", next_observations[i]) for i, info in enumerate(infos)])
        columns["obs"].append(observations[active])
        columns["actions"].append(actions[active])
        columns["rewards"].append(rewards[active])
        columns["next_obs"].append(final[active])
        columns["dones"].append(dones[active])
        observations = next_observations
    stacked = {name: np.concatenate(parts)[:n_transitions] for name, parts in columns.items()}
    return ReferenceAgent(
        stacked["obs"], stacked["actions"], stacked["rewards"], stacked["next_obs"], stacked["dones"], seed=seed
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--updates", type=int, default=200, help="updates per timed window")
    parser.add_argument("--windows", type=int, default=5, help="timed windows (the median is reported)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[32, 64, 256])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    agent = maritime_agent(seed=args.seed)
    result: dict[str, Any] = {
        "torch": th.__version__,
        "threads": args.threads,
        "load_average_start": [round(x, 2) for x in os.getloadavg()],
        "train_call_ms": {"32": round(train_call_ms(agent, 32, args.updates, args.windows), 3)},
        "pure_update_ms": {str(b): round(pure_update_ms(agent, b, args.updates, args.windows), 3) for b in args.batch_sizes},
        "documented_train_call_ms": {"32": DOCUMENTED_TRAIN_CALL_MS_B32},
        "documented_pure_update_ms": DOCUMENTED_PURE_UPDATE_MS,
    }
    result["replica_vs_documented"] = {
        "train_call_32": round(result["train_call_ms"]["32"] / DOCUMENTED_TRAIN_CALL_MS_B32, 3),
        **{
            f"pure_update_{b}": round(ms / DOCUMENTED_PURE_UPDATE_MS[b], 3)
            for b, ms in result["pure_update_ms"].items()
            if b in DOCUMENTED_PURE_UPDATE_MS
        },
    }
    result["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
