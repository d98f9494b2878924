"""Training throughput and decision latency of IQN, with sb3-contrib's QR-DQN measured in the same run; prints JSON.

Everything issue 3 asks to be measured, on one torch thread unless ``--threads`` says otherwise:

- ``grad_step_ms``: milliseconds per gradient step (replay sampling included) at batch 32 / 64 / 256 on a replay
  buffer of real MultiRobotVecEnv transitions, the median of ``--windows`` windows of ``--updates`` steps, the
  models interleaved window by window (one window moves by up to ±10 % with the machine's load). IQN uses
  ``MultiRobotPolicy`` (Lin et al.'s network, N = N' = 8); QR-DQN the same entity encoders and head
  (``MultiRobotExtractor`` + ``[156, 156]``) with as many quantiles (8).
  ``gemm_floor_ms`` is the time of the matrix products alone of one IQN step (online and target forward, backward),
  each product timed here on random tensors of its shape: no implementation of this network on this CPU in float32
  can do a step faster. ``IQN_autograd`` is the same IQN with ``explicit_backward=False`` (the update through
  autograd instead of :mod:`sb3_guider.iqn.fast.explicit_backward`), ``IQN_compiled`` with ``compile_update=True``
  (the whole gradient step through ``torch.compile``; compiled before the timing). The reference (Lin et al.'s
  ``Agent.train()``) is *documented* at 4.40 ms at batch 32 on one thread of this machine
  (``shared/docs/reference_lin_stack.md`` §8c), measured on another hour; ``reference_replica`` is that update
  rebuilt from its description (``benchmarks/reference_update.py``: the same network and loss as IQN's, tested,
  with the reference's deque replay, list-to-tensor conversion, autograd and ``th.optim.Adam``), timed in the
  same windows as the others, one ``Agent.train()`` call per step. ``train()`` with ``compile_update``
  draws the batches of a round at once (``FastUpdates._compiled_steps``), which one step per call cannot:
  ``grad_step_one_per_call_ms`` times ``train(gradient_steps=1)`` calls at batch 32 (what a run with one update per
  round sees, and what one ``Agent.train()`` call of the reference is), and ``pure_update_ms`` the compiled update
  alone on one pre-built batch, called back to back (the reference's documented "pure update on pre-built
  tensors": 3.85 ms; the replica's own, timed right after ours).
- ``decision_ms``: one deterministic ``predict`` (K = 32 fractions) for a batch of 1 and of 12 robots; the
  reference's documented 0.31 ms (1 robot) and 0.84 ms (12 robots in one forward).
- ``maritime_learn``: transitions (slot steps) per second of ``learn()`` on the Maritime curriculum's first stage
  (21 slots = 7 worlds x 3 robots, the reference replay ratio: one batch-32 update per VecEnv step of 21
  transitions), IQN vs QR-DQN on the same env and settings, after the warm-up.
- ``IQN_learner_process``: the same IQN with ``learner_process=True`` (updates in a second process, overlapped with
  acting: two cores); ``learner_process_start_up_s`` is what each ``learn()`` call spends starting that process
  and bringing its state back (see :func:`learn_rate`); ``IQN_learner_process_compiled`` adds
  ``compile_update=True`` (its start-up includes the learner's compiling, ``learner_process_compiled_start_up_s``).
  Every rate is a steady one: over the second half of one ``learn()`` call's steps (``maritime_learn_runs`` and
  ``cartpole_learn_runs`` list the repeats, of which the median is reported).
- ``cartpole_learn``: env steps per second of ``learn()`` on CartPole-v1 (train_freq 4, batch 32), in two pairings:
  ``small`` (IQN torso [64] + head [64], N = N' = 8, K = 32 vs QR-DQN [64, 64] with 8 quantiles) and ``wide`` (the
  issue's baseline, QR-DQN [256, 256] with 32 quantiles, vs IQN [256] + [256] with N = N' = 8 and with
  N = N' = 32, K = 32, the latter also with the learner process). Tianshou 2.0.1's IQN (K = 32, N = N' = 8, Net[64])
  is documented at 546 env steps/s here (``shared/docs/peers.md`` §C.3), not measured by this script.

Ratios (``ratios``) are against the baseline measured in the same run, except those marked ``documented``;
``reference_replica_vs_documented`` says how far the replica's times are from the reference's documented ones.

Usage: ``python benchmarks/train_throughput.py [--updates 200] [--windows 5] [--threads 1] [--quick]``
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from reference_update import ReferenceTrainer, maritime_agent  # noqa: E402
from reference_update import pure_update_ms as reference_pure_update_ms  # noqa: E402
from sb3_contrib import QRDQN  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm  # noqa: E402
from torch import nn  # noqa: E402

from guider_envs import ScenarioConfig, paper_curriculum  # noqa: E402
from sb3_guider import MultiRobotReplayBuffer, MultiRobotVecEnv  # noqa: E402
from sb3_guider.iqn import IQN  # noqa: E402
from sb3_guider.iqn.policies import ImplicitQuantileNetwork, MultiRobotExtractor  # noqa: E402

N_QUANTILES = 8
#: Documented elsewhere, not measured here (see the module docstring).
REFERENCE_GRAD_STEP_MS_B32 = 4.40
REFERENCE_PURE_UPDATE_MS_B32 = 3.85  # the same without its replay sampling, on pre-built tensors
REFERENCE_DECISION_MS = {"1": 0.31, "12": 0.84}
TIANSHOU_IQN_CARTPOLE_STEPS_PER_S = 546


def grad_step_ms(
    models: dict[str, OffPolicyAlgorithm | ReferenceTrainer],
    batch_size: int,
    n_updates: int,
    n_windows: int,
    steps_per_call: int | None = None,
) -> dict[str, float]:
    """
    Median milliseconds per gradient step of every model over ``n_windows`` windows of ``n_updates`` steps,
    interleaved window by window: ``train(gradient_steps=n_updates)`` once per window, or ``steps_per_call`` steps
    per ``train()`` call.
    """
    per_call = steps_per_call or n_updates
    for model in models.values():
        model.train(gradient_steps=10, batch_size=batch_size)  # warm-up
    windows: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(n_windows):
        for name, model in models.items():
            start = time.perf_counter()
            for _ in range(n_updates // per_call):
                model.train(gradient_steps=per_call, batch_size=batch_size)
            windows[name].append(1000.0 * (time.perf_counter() - start) / (n_updates // per_call * per_call))
    return {name: float(np.median(times)) for name, times in windows.items()}


@th.no_grad()
def pure_update_ms(model: IQN, batch_size: int, n_updates: int, n_windows: int) -> float:
    """
    Median milliseconds of one compiled update (``ExplicitBackward.update``) on one fixed, pre-built batch, called
    back to back, over ``n_windows`` windows: the reference's "pure update on pre-built tensors" measurement.
    """
    passes = model._explicit_passes()
    assert passes is not None
    adam = model._compiled_update_state(passes)
    assert adam is not None, "needs compile_update=True"
    settings = model._update_settings()
    data = model.replay_buffer.sample(batch_size)  # type: ignore[union-attr]
    target_taus, taus = model._step_fractions(1, batch_size)
    args = (data.observations, data.actions, taus, passes[1], data.next_observations, target_taus, data.rewards, data.dones)

    def update() -> None:
        passes[0].update(*args, model.gamma, settings, adam)

    return float(np.median([_time_ms(update, n_updates) for _ in range(n_windows)]))


def multi_robot_models(seed: int) -> dict[str, OffPolicyAlgorithm | ReferenceTrainer]:
    common: dict[str, Any] = dict(
        replay_buffer_class=MultiRobotReplayBuffer, learning_starts=10**9, buffer_size=100_000, seed=seed, device="cpu"
    )
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=5, n_obstacles=5, n_vortices=2), n_slots=10, seed=seed)
    iqn = IQN("MultiRobotPolicy", venv, n_tau_train=N_QUANTILES, n_tau_target=N_QUANTILES, **common)
    autograd = IQN(
        "MultiRobotPolicy", venv, n_tau_train=N_QUANTILES, n_tau_target=N_QUANTILES, explicit_backward=False, **common
    )
    qrdqn_kwargs = dict(features_extractor_class=MultiRobotExtractor, net_arch=[156, 156], n_quantiles=N_QUANTILES)
    qrdqn = QRDQN("MlpPolicy", venv, policy_kwargs=qrdqn_kwargs, max_grad_norm=0.5, **common)
    compiled = IQN("MultiRobotPolicy", venv, n_tau_train=N_QUANTILES, n_tau_target=N_QUANTILES, compile_update=True, **common)
    replica = ReferenceTrainer(maritime_agent(seed=seed))  # 5,000 real transitions, as in the documented timing
    return {"IQN": iqn, "IQN_autograd": autograd, "IQN_compiled": compiled, "QRDQN": qrdqn, "reference_replica": replica}


def _time_ms(fn: Any, repeats: int) -> float:
    for _ in range(10):
        fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return 1000.0 * (time.perf_counter() - start) / repeats


def gemm_floor_ms(net: ImplicitQuantileNetwork, batch_size: int, n_tau: int, repeats: int = 100) -> float:
    """
    Time of the matrix products of one IQN gradient step of ``net`` (no other work), each timed on random tensors.

    Online and target forward (every Linear: ``batch_size`` rows before the Hadamard product, ``batch_size * n_tau``
    after it), then the backward of the online network: the weight gradient of every Linear and the input gradient
    of every Linear whose input needs one (not the layers that read the observation or the cosine features).
    """
    rows_after = batch_size * n_tau
    after = {id(m) for m in [*net.tau_embedding.modules(), *net.head.modules()]}
    input_layers = {id(m) for m in net.tau_embedding.modules()}
    extractor = net.features_extractor
    if isinstance(extractor, MultiRobotExtractor):  # each encoder reads the observation
        input_layers |= {id(m) for m in extractor.modules()}
    elif net.torso:
        input_layers.add(id(next(m for m in net.torso.modules() if isinstance(m, nn.Linear))))
    total = 0.0
    for layer in net.modules():
        if not isinstance(layer, nn.Linear):
            continue
        rows = rows_after if id(layer) in after else batch_size
        x = th.randn(rows, layer.in_features)
        w = th.randn(layer.out_features, layer.in_features)
        grad = th.randn(rows, layer.out_features)
        forward = _time_ms(lambda x=x, w=w: x @ w.t(), repeats)
        weight_grad = _time_ms(lambda x=x, grad=grad: grad.t() @ x, repeats)
        input_grad = 0.0 if id(layer) in input_layers else _time_ms(lambda w=w, grad=grad: grad @ w, repeats)
        total += 2 * forward + weight_grad + input_grad  # online + target forward, online backward
    return total


def decision_ms(model: IQN, n_robots: int, repeats: int) -> float:
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=n_robots, n_obstacles=5, n_vortices=2), seed=1)
    observations = venv.reset()  # (n_robots, 39)
    return _time_ms(lambda: model.predict(observations, deterministic=True), repeats)


class StepClock(BaseCallback):
    """The time of every VecEnv step of a ``learn()`` call, with the timesteps done by then."""

    def __init__(self) -> None:
        super().__init__()
        self.marks: list[tuple[int, float]] = []

    def _on_step(self) -> bool:
        self.marks.append((self.num_timesteps, time.perf_counter()))
        return True


def learn_rate(model: OffPolicyAlgorithm, timesteps: int) -> tuple[float, float]:
    """
    Timesteps per second of one ``learn()`` call on a model past its warm-up, over the second half of the call's
    VecEnv steps, and the seconds the call spent beyond its steps at that rate (with a learner process: starting it,
    the learner's compiling with ``compile_update``, bringing its state back at the end; every ``learn()`` call
    starts a new one, on its first update).
    """
    clock = StepClock()
    start = time.perf_counter()
    model.learn(timesteps, reset_num_timesteps=False, callback=clock)
    total_s = time.perf_counter() - start
    (middle_steps, middle_s), (last_steps, last_s) = clock.marks[len(clock.marks) // 2], clock.marks[-1]
    rate = (last_steps - middle_steps) / (last_s - middle_s)
    return rate, total_s - timesteps / rate


def maritime_learn_steps_per_s(algo: str, vec_env_steps: int, seed: int) -> tuple[float, float]:
    """Slot steps per second of learn() on the first curriculum stage (21 slots), after 2,100 warm-up transitions."""
    curriculum = paper_curriculum(currents=True, stage_steps=500_000)
    venv = MultiRobotVecEnv("maritime", curriculum=curriculum, n_slots=21, seed=seed)
    common: dict[str, Any] = dict(
        replay_buffer_class=MultiRobotReplayBuffer, learning_starts=2000, buffer_size=200_000, batch_size=32,
        target_update_interval=10_000, seed=seed, device="cpu",
    )  # fmt: skip
    if algo.startswith("IQN"):
        model: OffPolicyAlgorithm = IQN(
            "MultiRobotPolicy",
            venv,
            train_freq=20,
            learner_process="learner_process" in algo,
            compile_update=algo.endswith("compiled"),
            **common,
        )
    else:  # QR-DQN counts train_freq in VecEnv steps: 1 step of 21 transitions, as IQN's 20 transitions rounds to
        kwargs = dict(features_extractor_class=MultiRobotExtractor, net_arch=[156, 156], n_quantiles=N_QUANTILES)
        model = QRDQN("MlpPolicy", venv, train_freq=1, policy_kwargs=kwargs, max_grad_norm=0.5, **common)
    model.learn(2100)
    return learn_rate(model, vec_env_steps * 21)


def cartpole_models(seed: int) -> dict[str, dict[str, Any]]:
    common: dict[str, Any] = dict(learning_starts=1000, train_freq=4, batch_size=32, seed=seed, device="cpu")
    small, wide = dict(torso_arch=[64], net_arch=[64]), dict(torso_arch=[256], net_arch=[256])
    env = "CartPole-v1"
    return {
        "small": {
            "QRDQN": lambda: QRDQN("MlpPolicy", env, policy_kwargs=dict(net_arch=[64, 64], n_quantiles=N_QUANTILES), **common),
            "IQN": lambda: IQN("MlpPolicy", env, policy_kwargs=small, **common),
            "IQN_learner_process": lambda: IQN("MlpPolicy", env, policy_kwargs=small, learner_process=True, **common),
        },
        "wide": {
            "QRDQN": lambda: QRDQN("MlpPolicy", env, policy_kwargs=dict(net_arch=[256, 256], n_quantiles=32), **common),
            "IQN": lambda: IQN("MlpPolicy", env, policy_kwargs=wide, **common),
            "IQN_N32": lambda: IQN("MlpPolicy", env, n_tau_train=32, n_tau_target=32, policy_kwargs=wide, **common),
            "IQN_N32_learner_process": lambda: IQN(
                "MlpPolicy", env, n_tau_train=32, n_tau_target=32, policy_kwargs=wide, learner_process=True, **common
            ),
        },
    }


def learn_steps_per_s(make: Any, total_timesteps: int) -> tuple[float, float]:
    model = make()
    model.learn(model.learning_starts + 200)  # the warm-up (and a first learner process)
    return learn_rate(model, total_timesteps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=200, help="gradient steps per timed window")
    parser.add_argument("--windows", type=int, default=5, help="timed windows per batch size (the median is reported)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[32, 64, 256])
    parser.add_argument("--learn-steps", type=int, default=8000, help="CartPole steps per learn() call")
    parser.add_argument("--maritime-steps", type=int, default=3000, help="Maritime VecEnv steps per learn() call")
    parser.add_argument("--repeats", type=int, default=3, help="learn() repetitions (the median is reported)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="tiny sizes (a smoke test of the script, not a measurement)")
    args = parser.parse_args()
    if args.quick:
        vars(args).update(updates=20, windows=1, batch_sizes=[32], learn_steps=1200, maritime_steps=20, repeats=1)
    th.set_num_threads(args.threads)

    result: dict[str, Any] = {
        "torch": th.__version__,
        "threads": args.threads,
        "machine": platform.processor() or platform.machine(),
        "load_average_start": [round(x, 2) for x in os.getloadavg()],
        "n_quantiles": N_QUANTILES,
        "grad_step_ms": {},
    }
    models = multi_robot_models(args.seed)
    for model in models.values():
        if isinstance(model, OffPolicyAlgorithm):
            model.learn(3000)  # random-action transitions into the buffer (learning_starts is never reached)
    for batch_size in args.batch_sizes:  # the models interleaved, so that machine noise hits them alike
        for name, ms in grad_step_ms(models, batch_size, args.updates, args.windows).items():
            result["grad_step_ms"].setdefault(name, {})[str(batch_size)] = round(ms, 3)
    one_per_call = {name: models[name] for name in ("IQN", "IQN_compiled", "QRDQN", "reference_replica")}
    result["grad_step_one_per_call_ms"] = {
        name: {"32": round(ms, 3)} for name, ms in grad_step_ms(one_per_call, 32, args.updates, args.windows, 1).items()
    }
    compiled, replica = models["IQN_compiled"], models["reference_replica"]
    assert isinstance(compiled, IQN)
    assert isinstance(replica, ReferenceTrainer)
    result["pure_update_ms"] = {
        "IQN_compiled": {"32": round(pure_update_ms(compiled, 32, args.updates, args.windows), 3)},
        "reference_replica": {"32": round(reference_pure_update_ms(replica.agent, 32, args.updates, args.windows), 3)},
    }
    iqn = models["IQN"]
    assert isinstance(iqn, IQN)
    result["gemm_floor_ms"] = {str(b): round(gemm_floor_ms(iqn.quantile_net, b, N_QUANTILES), 3) for b in args.batch_sizes}
    result["decision_ms"] = {str(n): round(decision_ms(iqn, n, 20 * args.updates), 3) for n in (1, 12)}

    maritime_runs: dict[str, list[float]] = {
        "IQN": [],
        "IQN_learner_process": [],
        "IQN_learner_process_compiled": [],
        "QRDQN": [],
    }
    cartpole: dict[str, dict[str, list[float]]] = {}
    start_up_s: list[float] = []
    compiled_start_up_s: list[float] = []
    for _ in range(args.repeats):
        for name in maritime_runs:
            rate, start_up = maritime_learn_steps_per_s(name, args.maritime_steps, args.seed)
            maritime_runs[name].append(rate)
            start_up_s += [start_up] if name == "IQN_learner_process" else []
            compiled_start_up_s += [start_up] if name == "IQN_learner_process_compiled" else []
        for pairing, makers in cartpole_models(args.seed).items():
            for name, make in makers.items():
                rate, _ = learn_steps_per_s(make, args.learn_steps)
                cartpole.setdefault(pairing, {}).setdefault(name, []).append(rate)
    result["maritime_learn_steps_per_s"] = {name: round(float(np.median(v)), 1) for name, v in maritime_runs.items()}
    result["maritime_learn_runs"] = {name: [round(rate, 1) for rate in v] for name, v in maritime_runs.items()}
    result["learner_process_start_up_s"] = round(float(np.median(start_up_s)), 2)
    result["learner_process_compiled_start_up_s"] = round(float(np.median(compiled_start_up_s)), 2)
    maritime = result["maritime_learn_steps_per_s"]
    result["cartpole_learn_steps_per_s"] = {
        pairing: {name: round(float(np.median(v)), 1) for name, v in runs.items()} for pairing, runs in cartpole.items()
    }
    result["cartpole_learn_runs"] = {
        pairing: {name: [round(rate, 1) for rate in v] for name, v in runs.items()} for pairing, runs in cartpole.items()
    }
    cp = result["cartpole_learn_steps_per_s"]
    result["ratios"] = {
        "maritime_learn_iqn_vs_qrdqn": round(maritime["IQN"] / maritime["QRDQN"], 3),
        "maritime_learn_iqn_learner_process_vs_qrdqn": round(maritime["IQN_learner_process"] / maritime["QRDQN"], 3),
        "maritime_learn_iqn_learner_process_vs_iqn": round(maritime["IQN_learner_process"] / maritime["IQN"], 3),
        "maritime_learn_iqn_learner_process_compiled_vs_qrdqn": round(
            maritime["IQN_learner_process_compiled"] / maritime["QRDQN"], 3
        ),
        "cartpole_small_iqn_vs_qrdqn": round(cp["small"]["IQN"] / cp["small"]["QRDQN"], 3),
        "cartpole_small_iqn_learner_process_vs_qrdqn": round(cp["small"]["IQN_learner_process"] / cp["small"]["QRDQN"], 3),
        "cartpole_wide_iqn_vs_qrdqn": round(cp["wide"]["IQN"] / cp["wide"]["QRDQN"], 3),
        "cartpole_wide_iqn_n32_vs_qrdqn": round(cp["wide"]["IQN_N32"] / cp["wide"]["QRDQN"], 3),
        "cartpole_wide_iqn_n32_learner_process_vs_qrdqn": round(
            cp["wide"]["IQN_N32_learner_process"] / cp["wide"]["QRDQN"], 3
        ),
        "cartpole_small_iqn_vs_tianshou_documented": round(cp["small"]["IQN"] / TIANSHOU_IQN_CARTPOLE_STEPS_PER_S, 3),
        "cartpole_small_iqn_learner_process_vs_tianshou_documented": round(
            cp["small"]["IQN_learner_process"] / TIANSHOU_IQN_CARTPOLE_STEPS_PER_S, 3
        ),
        "decision_reference_documented_vs_iqn": {
            n: round(REFERENCE_DECISION_MS[n] / ms, 3) for n, ms in result["decision_ms"].items()
        },
    }
    if "32" in result["grad_step_ms"]["IQN"]:
        iqn_b32 = result["grad_step_ms"]["IQN"]["32"]
        result["ratios"]["grad_step_b32_reference_documented_vs_iqn"] = round(REFERENCE_GRAD_STEP_MS_B32 / iqn_b32, 3)
        result["ratios"]["grad_step_b32_iqn_vs_gemm_floor"] = round(iqn_b32 / result["gemm_floor_ms"]["32"], 3)
        result["ratios"]["grad_step_b32_autograd_vs_explicit_backward"] = round(
            result["grad_step_ms"]["IQN_autograd"]["32"] / iqn_b32, 3
        )
        compiled_b32 = result["grad_step_ms"]["IQN_compiled"]["32"]
        result["ratios"]["grad_step_b32_reference_documented_vs_iqn_compiled"] = round(
            REFERENCE_GRAD_STEP_MS_B32 / compiled_b32, 3
        )
        result["ratios"]["grad_step_b32_autograd_vs_iqn_compiled"] = round(
            result["grad_step_ms"]["IQN_autograd"]["32"] / compiled_b32, 3
        )
        result["ratios"]["grad_step_b32_one_per_call_reference_documented_vs_iqn_compiled"] = round(
            REFERENCE_GRAD_STEP_MS_B32 / result["grad_step_one_per_call_ms"]["IQN_compiled"]["32"], 3
        )
        result["ratios"]["pure_update_b32_reference_documented_vs_iqn_compiled"] = round(
            REFERENCE_PURE_UPDATE_MS_B32 / result["pure_update_ms"]["IQN_compiled"]["32"], 3
        )
        replica_b32 = result["grad_step_ms"]["reference_replica"]["32"]
        replica_pure_b32 = result["pure_update_ms"]["reference_replica"]["32"]
        result["ratios"]["grad_step_b32_reference_replica_vs_iqn_compiled"] = round(replica_b32 / compiled_b32, 3)
        result["ratios"]["grad_step_b32_one_per_call_reference_replica_vs_iqn_compiled"] = round(
            result["grad_step_one_per_call_ms"]["reference_replica"]["32"]
            / result["grad_step_one_per_call_ms"]["IQN_compiled"]["32"],
            3,
        )
        result["ratios"]["pure_update_b32_reference_replica_vs_iqn_compiled"] = round(
            replica_pure_b32 / result["pure_update_ms"]["IQN_compiled"]["32"], 3
        )
        result["ratios"]["reference_replica_vs_documented"] = {
            "grad_step_b32": round(replica_b32 / REFERENCE_GRAD_STEP_MS_B32, 3),
            "pure_update_b32": round(replica_pure_b32 / REFERENCE_PURE_UPDATE_MS_B32, 3),
        }
    result["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
