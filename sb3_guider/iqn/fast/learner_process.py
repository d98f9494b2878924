"""
Gradient updates in a second process, overlapped with acting and simulation (``IQN(..., learner_process=True)``).

An off-policy ``learn()`` on one core alternates between collecting transitions (the policy's forward pass and the
simulator) and gradient updates; Python's GIL keeps threads from overlapping the two (measured: both got slower).
:class:`LearnerProcess` runs the updates in a spawned process that holds a replica of the algorithm (policy, target
network, optimizer, replay buffer) and overlaps them with the collection in the main process:

- Every ``train()`` call of the main process sends the next update round (the replay-buffer rows written since the
  last round, how many target-network updates ``_on_step`` did in between, the progress for the learning-rate
  schedule), then waits for the *previous* round to finish and copies its online parameters (through shared memory)
  into the policy. Collection then goes on while the learner trains, and the learner finds its next round waiting
  when it finishes one, so neither side waits for the other's bookkeeping.
- The learner's rounds see the same data as in one process (its buffer gets every row before the round that would
  have sampled it); the one difference is that **acting uses parameters one update round old**.
- The main process's own target network is not used while the learner runs (its ``_on_step`` updates it as always,
  and the learner repeats those updates on its replica, before the next round); ``save()``, ``learn()``'s end and
  :meth:`sync` bring the whole state back (online and target networks, optimizer,
  update count), so checkpoints and ``model.save`` hold exactly what one process would have.

The learner is a *spawned* process, so (as for SubprocVecEnv) the script that calls ``learn()`` needs the
``if __name__ == "__main__":`` guard: the child re-imports the main module, and without the guard it runs the
training again and dies in Python's bootstrapping check. The main process then raises at once, with that fix, as
soon as the child is gone (it watches the process's sentinel along with the pipe; the model travels through shared
memory, not through the process's start-up pipe, which would block on a child that died before reading it).

Runs are reproducible from a seed: the learner samples with its own generators, seeded from the model's seed and
``num_timesteps`` when it starts; the main process's generators serve acting only. The learner keeps its own copy of
the replay buffer, so the buffer's memory counts twice.
"""

from __future__ import annotations

import io
import multiprocessing as mp
import traceback
from multiprocessing.connection import Connection, wait
from multiprocessing.shared_memory import SharedMemory
from typing import Any, NoReturn, Protocol

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import set_random_seed


class LearnedModel(Protocol):
    """What the learner reads and sets of the IQN model whose updates it runs (a protocol, so that this module, which
    :mod:`sb3_guider.iqn.fast.updates` imports, does not import :class:`~sb3_guider.iqn.IQN` back)."""

    policy: Any
    quantile_net: Any
    replay_buffer: Any
    logger: Any
    device: Any
    n_envs: int
    seed: int | None
    num_timesteps: int
    target_update_interval: int
    learner_process: bool
    _n_calls: int
    _n_updates: int
    _current_progress_remaining: float

    def save(self, *args: Any, **kwargs: Any) -> Any: ...
    def set_logger(self, *args: Any, **kwargs: Any) -> Any: ...
    def train(self, *args: Any, **kwargs: Any) -> Any: ...
    def _on_step(self, *args: Any, **kwargs: Any) -> Any: ...
    def _update_target_network(self, *args: Any, **kwargs: Any) -> Any: ...
    def _explicit_passes(self, *args: Any, **kwargs: Any) -> Any: ...
    def _compiled_update_state(self, *args: Any, **kwargs: Any) -> Any: ...


#: Seconds to wait for the learner to start, to answer a round, and to exit.
START_TIMEOUT_S = 300.0
ROUND_TIMEOUT_S = 600.0
EXIT_TIMEOUT_S = 30.0

BufferArrays = dict[str, Any]  # name -> ndarray, or name -> {key: ndarray} for Dict observations


def storage_arrays(buffer: ReplayBuffer) -> BufferArrays:
    """The arrays of ``buffer`` with one entry per position (``shape[0] == buffer_size``), by attribute name."""
    arrays: BufferArrays = {}
    for name, value in vars(buffer).items():
        if isinstance(value, np.ndarray) and value.ndim > 0 and value.shape[0] == buffer.buffer_size:
            arrays[name] = value
        elif isinstance(value, dict) and value and all(isinstance(v, np.ndarray) for v in value.values()):
            if all(v.ndim > 0 and v.shape[0] == buffer.buffer_size for v in value.values()):
                arrays[name] = value
    return arrays


def _rows_since(buffer: ReplayBuffer, start_pos: int, start_full: bool) -> np.ndarray:
    """Positions written since the buffer stood at ``(start_pos, start_full)`` (all of them after a whole wrap)."""
    n_rows = (buffer.pos - start_pos) % buffer.buffer_size
    if n_rows == 0 and buffer.full and not start_full:  # exactly one wrap
        n_rows = buffer.buffer_size
    return (start_pos + np.arange(n_rows)) % buffer.buffer_size


def _take(arrays: BufferArrays, rows: np.ndarray) -> BufferArrays:
    return {
        name: {key: array[rows] for key, array in value.items()} if isinstance(value, dict) else value[rows]
        for name, value in arrays.items()
    }


def _put(arrays: BufferArrays, rows: np.ndarray, values: BufferArrays) -> None:
    for name, value in values.items():
        if isinstance(value, dict):
            for key, array in value.items():
                arrays[name][key][rows] = array
        else:
            arrays[name][rows] = value


def _parameters(model: LearnedModel) -> list[th.nn.Parameter]:
    """The parameters that acting reads: the online network's."""
    return list(model.quantile_net.parameters())


class LearnerProcess:
    """
    The learner process of one ``learn()`` call of ``model`` (see the module docstring).

    :param model: The algorithm, with its replay buffer filled up to the first update
    :param n_threads: Torch threads of the learner process
    """

    def __init__(self, model: LearnedModel, n_threads: int = 1) -> None:
        buffer = model.replay_buffer
        if buffer is None:
            raise ValueError("the model has no replay buffer")
        self._parameters = _parameters(model)
        if any(p.dtype != th.float32 for p in self._parameters):
            raise ValueError("learner_process=True needs float32 network parameters (they travel as float32)")
        self._sizes = [p.numel() for p in self._parameters]
        n_parameters = sum(self._sizes)
        # Two slots, written by alternate rounds: the learner writes one while the main process reads the other
        self._shared = SharedMemory(create=True, size=2 * 4 * n_parameters)
        self._slots = th.frombuffer(self._shared.buf, dtype=th.float32, count=2 * n_parameters).view(2, n_parameters)
        self._arrays = storage_arrays(buffer)
        self._synced: tuple[int, bool] | None = None  # the buffer's (pos, full) the learner has (None: nothing yet)
        self._n_sent = 0  # rounds sent
        self._n_in_flight = 0  # rounds sent and not answered (at most 2)
        self._n_calls = model._n_calls  # the replica has the target updates of _on_step's calls up to here
        self.failed = False  # the process failed or exited: its state cannot be brought back

        model_bytes = io.BytesIO()
        model.save(model_bytes)  # without the replay buffer, which goes over as rows
        # Through shared memory: start() writes its arguments into a pipe that a child dying in its bootstrapping
        # (no main guard) never reads, and a write over the pipe's 64 KiB would then block start() for ever.
        size = len(model_bytes.getbuffer())
        memory = SharedMemory(create=True, size=max(size, 1))
        memory.buf[:size] = model_bytes.getbuffer()  # type: ignore[index]  # (typeshed: buf may be None)
        self._model_memory: SharedMemory | None = memory
        seed = None
        if model.seed is not None:
            seed = int(np.random.SeedSequence([model.seed, model.num_timesteps]).generate_state(1)[0])
        context = mp.get_context("spawn")  # no fork: the parent may hold OpenMP / MKL threads
        self._connection, child_connection = context.Pipe()
        self._process = context.Process(
            target=_learner_main,
            args=(child_connection, type(model), (memory.name, size), str(model.device), self._shared.name),
            kwargs={"seed": seed, "n_threads": n_threads},
            name="sb3_guider-learner",
            daemon=True,
        )
        try:
            self._process.start()
            child_connection.close()
            self._receive("ready", START_TIMEOUT_S)
        except BaseException:
            self.close()
            raise
        self._free_model_memory()

    def _free_model_memory(self) -> None:
        if self._model_memory is not None:
            self._model_memory.close()
            self._model_memory.unlink()
            self._model_memory = None

    def _exited(self, expected: str) -> NoReturn:
        self._process.join(EXIT_TIMEOUT_S)  # reap it, for its exit code
        reason = f"the learner process exited (exit code {self._process.exitcode})"
        if expected == "ready":
            reason += (
                " before it started. The usual cause: the script that calls learn() has no "
                '`if __name__ == "__main__":` guard, so the spawned learner process re-imports it, runs the training '
                "again and dies in Python's bootstrapping check (its error is printed above). Put the code that "
                'trains under `if __name__ == "__main__":`, as for SubprocVecEnv (or use learner_process=False)'
            )
        self._fail(reason)

    def _receive(self, expected: str, timeout: float) -> tuple[Any, ...]:
        try:
            # The pipe or the process's sentinel: a child that dies without a word (or before it got its end of
            # the pipe) is noticed at once, not after the timeout
            ready = wait([self._connection, self._process.sentinel], timeout)
            if not ready:
                self._fail(f"the learner process did not answer within {timeout:.0f} s (waiting for {expected!r})")
            if self._connection not in ready and not self._connection.poll():
                self._exited(expected)
            message = self._connection.recv()
        except (EOFError, OSError):
            self._exited(expected)
        if message[0] == "error":
            self._fail(f"the learner process failed:\n{message[1]}")
        if message[0] != expected:
            self._fail(f"the learner process answered {message[0]!r}, expected {expected!r}")
        return message[1:]

    def _fail(self, reason: str) -> NoReturn:
        self.failed = True  # its state cannot be brought back any more
        raise RuntimeError(reason) from None

    def _send(self, kind: str, request: dict[str, Any]) -> None:
        try:
            self._connection.send((kind, request))
        except OSError:  # the process is gone: say why, from its last message if it left one
            self._receive("error", timeout=1.0)

    def _buffer_delta(self, buffer: ReplayBuffer) -> dict[str, Any]:
        if self._synced is None:  # the first round: every stored row
            rows = np.arange(buffer.buffer_size if buffer.full else buffer.pos)
        else:
            rows = _rows_since(buffer, *self._synced)
        self._synced = (buffer.pos, buffer.full)
        return {"rows": rows, "values": _take(self._arrays, rows), "pos": buffer.pos, "full": buffer.full}

    def _target_updates(self, model: LearnedModel) -> int:
        """The target-network updates ``model._on_step`` did since the last request: the learner does them next."""
        period = max(model.target_update_interval // model.n_envs, 1)  # (as IQN._on_step counts)
        n_updates = model._n_calls // period - self._n_calls // period
        self._n_calls = model._n_calls
        return n_updates

    def _receive_round(self, model: LearnedModel) -> None:
        """Wait for the oldest round in flight: its log values go to ``model.logger``, its parameters to the policy."""
        values, excluded, n_updates, slot = self._receive("trained", ROUND_TIMEOUT_S)
        self._n_in_flight -= 1
        for key, value in values.items():
            model.logger.record(key, value, exclude=excluded.get(key))
        model._n_updates = n_updates
        with th.no_grad():
            for parameter, chunk in zip(self._parameters, self._slots[slot].split(self._sizes), strict=True):
                parameter.copy_(chunk.view_as(parameter))

    def wait(self, model: LearnedModel) -> None:
        """Wait for every round in flight (the policy then has the learner's newest parameters)."""
        while self._n_in_flight > 0:
            self._receive_round(model)

    def update(self, model: LearnedModel, gradient_steps: int, batch_size: int) -> None:
        """Send ``gradient_steps`` updates of ``batch_size``, then wait for the round before it, if any."""
        assert model.replay_buffer is not None
        request = {
            "slot": self._n_sent % 2,
            "gradient_steps": gradient_steps,
            "batch_size": batch_size,
            "target_updates": self._target_updates(model),
            "progress_remaining": model._current_progress_remaining,
            "num_timesteps": model.num_timesteps,
            "buffer": self._buffer_delta(model.replay_buffer),
        }
        self._send("train", request)
        self._n_sent += 1
        self._n_in_flight += 1
        while self._n_in_flight > 1:
            self._receive_round(model)

    def sync(self, model: LearnedModel) -> None:
        """Bring the learner's whole state into ``model``: networks, optimizer, target updates not yet done."""
        self.wait(model)
        self._send("state", {"target_updates": self._target_updates(model)})
        policy_state, optimizer_state, n_updates = self._receive("state", ROUND_TIMEOUT_S)
        model.policy.load_state_dict(policy_state)
        model.policy.optimizer.load_state_dict(optimizer_state)
        model._n_updates = n_updates

    def close(self) -> None:
        """Stop the process and free the shared memory (the state is not brought back: :meth:`sync` first)."""
        if self._process.is_alive():
            try:
                self._connection.send(("close", {}))
            except (BrokenPipeError, OSError):
                pass
            self._process.join(EXIT_TIMEOUT_S)
            if self._process.is_alive():
                self._process.terminate()
                self._process.join(EXIT_TIMEOUT_S)
        self._connection.close()
        self._free_model_memory()
        del self._slots  # the tensor holds the shared buffer's memory
        self._shared.close()
        self._shared.unlink()


class _FlatAdam(th.optim.Adam):
    """Adam on one flat parameter whose gradient tensor is kept and zeroed in place: the module's gradients view it."""

    def zero_grad(self, set_to_none: bool = True) -> None:
        for group in self.param_groups:
            for parameter in group["params"]:
                parameter.grad.zero_()


class _FlatParameters:
    """
    Learner side only: the online network's parameters become views of one flat parameter, their gradients views of
    its gradient, and Adam steps that one tensor. Zeroing, clipping, the Adam update and the copy to shared memory are
    then one kernel each instead of one per tensor (the same arithmetic). Used when the optimizer is a one-group
    ``th.optim.Adam`` over exactly the online network's float32 parameters (:meth:`applies`).

    :param model: The learner's replica; its ``policy.optimizer`` is replaced by the flat one
    """

    def __init__(self, model: LearnedModel) -> None:
        self.original = model.policy.optimizer
        self.parameters = _parameters(model)
        self.slices = []
        offset = 0
        for parameter in self.parameters:
            self.slices.append(slice(offset, offset + parameter.numel()))
            offset += parameter.numel()
        self.flat = th.nn.Parameter(th.cat([p.detach().reshape(-1) for p in self.parameters]))  # (n_parameters,)
        self.flat.grad = th.zeros_like(self.flat)
        for parameter, part in zip(self.parameters, self.slices, strict=True):
            parameter.data = self.flat.data[part].view_as(parameter)
            parameter.grad = self.flat.grad[part].view_as(parameter)
        group = self.original.param_groups[0]
        self.optimizer = _FlatAdam([self.flat], **self.original.defaults)
        self.optimizer.param_groups[0]["lr"] = group["lr"]
        states = [self.original.state[p] for p in self.parameters if p in self.original.state]
        if states:  # a resumed run: the moments per parameter, concatenated in the same order
            flat_state = {"step": states[0]["step"].clone()}
            for key in states[0]:
                if key != "step":
                    flat_state[key] = th.cat([state[key].reshape(-1) for state in states])
            self.optimizer.state[self.flat] = flat_state
        model.policy.optimizer = self.optimizer

    @staticmethod
    def applies(model: LearnedModel) -> bool:
        if model._compiled_update_state(model._explicit_passes()) is not None:
            return False  # the compiled update clips and steps Adam itself, on the per-parameter layout
        optimizer = model.policy.optimizer
        parameters = _parameters(model)
        if type(optimizer) is not th.optim.Adam or len(optimizer.param_groups) != 1:
            return False
        if [id(p) for p in optimizer.param_groups[0]["params"]] != [id(p) for p in parameters]:
            return False
        if any(p.dtype != th.float32 or p.device != parameters[0].device for p in parameters):
            return False
        states = [optimizer.state[p] for p in parameters if p in optimizer.state]
        return not states or (len(states) == len(parameters) and len({int(state["step"]) for state in states}) == 1)

    def optimizer_state_dict(self) -> dict[str, Any]:
        """The flat optimizer's state in the per-parameter layout of the main process's optimizer."""
        flat_state = self.optimizer.state.get(self.flat, {})
        self.original.state.clear()
        for parameter, part in zip(self.parameters, self.slices, strict=True):
            if flat_state:
                self.original.state[parameter] = {
                    key: value.clone() if key == "step" else value[part].view_as(parameter).clone()
                    for key, value in flat_state.items()
                }
        self.original.param_groups[0]["lr"] = self.optimizer.param_groups[0]["lr"]
        return self.original.state_dict()


def _learner_main(
    connection: Connection,
    algorithm_class: Any,  # the model's class (IQN or a subclass): its ``load``
    model_memory: tuple[str, int],
    device: str,
    shared_name: str,
    seed: int | None = None,
    n_threads: int = 1,
) -> None:
    """The learner process: a replica of the model that trains on the rounds it receives."""
    shared = None
    slots: th.Tensor | None = None
    try:
        th.set_num_threads(n_threads)
        if seed is not None:
            set_random_seed(seed)
        memory = SharedMemory(name=model_memory[0])
        try:
            model_bytes = bytes(memory.buf[: model_memory[1]])  # type: ignore[index]
        finally:
            memory.close()
        model = algorithm_class.load(io.BytesIO(model_bytes), device=device)
        model.learner_process = False  # the replica trains itself
        model.set_logger(Logger(folder=None, output_formats=[]))
        assert model.replay_buffer is not None
        arrays = storage_arrays(model.replay_buffer)
        parameters = _parameters(model)
        shared = SharedMemory(name=shared_name)
        n_parameters = sum(p.numel() for p in parameters)
        slots = th.frombuffer(shared.buf, dtype=th.float32, count=2 * n_parameters).view(2, n_parameters)
        flat = _FlatParameters(model) if _FlatParameters.applies(model) else None
        on_cpu = all(p.device.type == "cpu" for p in parameters)
        # Flat views of contiguous parameters, made once (every update writes the parameters in place; ~40 us a round)
        views = [p.detach().view(-1) for p in parameters] if all(p.is_contiguous() for p in parameters) else None
        connection.send(("ready",))
        while True:
            kind, request = connection.recv()
            if kind == "close":
                break
            for _ in range(request["target_updates"]):
                model._update_target_network()
            if kind == "state":
                policy_state = {key: value.clone() for key, value in model.policy.state_dict().items()}  # no views
                optimizer_state = flat.optimizer_state_dict() if flat else model.policy.optimizer.state_dict()
                connection.send(("state", policy_state, optimizer_state, model._n_updates))
                continue
            delta = request["buffer"]
            _put(arrays, delta["rows"], delta["values"])
            model.replay_buffer.pos, model.replay_buffer.full = delta["pos"], delta["full"]
            model._current_progress_remaining = request["progress_remaining"]
            model.num_timesteps = request["num_timesteps"]
            model.train(gradient_steps=request["gradient_steps"], batch_size=request["batch_size"])
            with th.no_grad():
                if flat:
                    slots[request["slot"]].copy_(flat.flat)
                else:
                    parts = views if views is not None else [p.detach().reshape(-1) for p in parameters]
                    if on_cpu:
                        th.cat(parts, out=slots[request["slot"]])
                    else:  # (a copy, not cat(out=...): the slots are in host memory)
                        slots[request["slot"]].copy_(th.cat(parts))
            logger = model.logger
            values, excluded = dict(logger.name_to_value), dict(logger.name_to_excluded)
            connection.send(("trained", values, excluded, model._n_updates, request["slot"]))
            logger.name_to_value.clear()
            logger.name_to_count.clear()
            logger.name_to_excluded.clear()
    except (EOFError, KeyboardInterrupt):  # the main process went away or was interrupted
        pass
    except BaseException:
        try:
            connection.send(("error", traceback.format_exc()))
        except (BrokenPipeError, OSError):
            pass
    finally:
        if shared is not None:
            slots = None  # release the view before closing the shared memory
            shared.close()
        connection.close()
