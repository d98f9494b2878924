"""
The IQN update of a ReLU quantile network with its backward pass written out (``IQN(..., explicit_backward=True)``).

A batch-32 update of Lin et al.'s network is ~90 M multiply-adds in a dozen matrix products, which one CPU core does
in ~1.3-1.6 ms; through autograd the update took ~3.5-4.5 ms, the rest being the dispatch of some hundred small
operators, autograd's graph and the elementwise work around the products. The passes here do the same arithmetic
without autograd: forward, one ``addmm`` + in-place ReLU per layer, keeping the activations; backward, per layer the
ReLU mask (``threshold_backward``, the operator autograd itself uses), the weight gradient ``gradᵀ · input``, the bias
gradient and the input gradient ``grad · W``. The quantile Huber loss's gradient with respect to the chosen quantiles
is the closed form ``Σ_j w_ij · clamp(θ_i − y_j, −κ, κ) / (κ N' B)``. The gradients equal autograd's (the same
products; ``tests/iqn/test_explicit_backward.py`` compares them, and 200 updates of both came out bit-identical on
the development machine).

It covers the networks the policies build by default: an :class:`~sb3_guider.iqn.networks.ImplicitQuantileNetwork`
whose features extractor is :class:`~sb3_guider.iqn.networks.MultiRobotExtractor` (ReLU encoders) or SB3's
``FlattenExtractor``, whose torso and head are ``create_mlp`` stacks of biased ``Linear`` layers with ReLU, on float32
parameters that all require gradients. :func:`explicit_backward_for` says why another network is not covered, and
IQN then trains it through autograd as before.

With ``IQN(compile_update=True)``, :meth:`ExplicitBackward.update` runs the whole gradient step (TD targets, loss and
gradient, clipping, Adam on the optimizer's own state) as one ``torch.compile``d function. Acting uses the eager
forward pass, averaged over the fractions before the output layer (``IQNPolicy._acting_values``).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import torch as th
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_guider.iqn.networks import ImplicitQuantileNetwork, MultiRobotExtractor, _batch_size
from sb3_guider.iqn.utils import td_targets

_threshold_backward = th.ops.aten.threshold_backward  # grad · (output > 0): ReLU's backward from its output


class _NotCovered(Exception):
    """Why a network is not covered (caught by :func:`explicit_backward_for`)."""


def _relu_stack(part: str, modules: nn.Sequential, with_output_layer: bool = False) -> list[nn.Linear]:
    """The Linear layers of ``[Linear, ReLU] * k``, then one more Linear if ``with_output_layer``."""
    layers = list(modules)
    output_layer = layers.pop() if with_output_layer and layers else None
    if with_output_layer and not isinstance(output_layer, nn.Linear):
        raise _NotCovered(f"the {part} does not end in a Linear layer")
    linears, activations = layers[::2], layers[1::2]
    if len(linears) != len(activations) or not all(
        isinstance(linear, nn.Linear) and type(activation) is nn.ReLU
        for linear, activation in zip(linears, activations, strict=True)
    ):
        raise _NotCovered(f"a hidden layer of the {part} is not Linear followed by ReLU")
    hidden: list[nn.Linear] = linears  # type: ignore[assignment]  # checked above
    return [*hidden, output_layer] if isinstance(output_layer, nn.Linear) else hidden


def _single_layer(part: str, modules: nn.Sequential) -> nn.Linear:
    layers = _relu_stack(part, modules)
    if len(layers) != 1:
        raise _NotCovered(f"the {part} is not one Linear + ReLU")
    return layers[0]


def explicit_backward_for(net: nn.Module, compile: bool = False) -> ExplicitBackward | str:
    """
    :param net: A quantile network
    :param compile: Run its passes through ``torch.compile`` (see :class:`ExplicitBackward`)
    :return: Its :class:`ExplicitBackward`, or a sentence saying why the network is not covered
    """
    if type(net) is not ImplicitQuantileNetwork:
        return f"{type(net).__name__} is not an ImplicitQuantileNetwork"
    extractor = net.features_extractor
    try:
        if type(extractor) is MultiRobotExtractor:
            encoders = [
                _single_layer("entity encoder", encoder)
                for encoder in (extractor.ego_encoder, extractor.static_encoder, extractor.dynamic_encoder)
            ]
        elif type(extractor) is FlattenExtractor:
            encoders = []
        else:
            raise _NotCovered(
                f"the features extractor {type(extractor).__name__} is neither MultiRobotExtractor nor FlattenExtractor"
            )
        torso = _relu_stack("torso", net.torso)
        tau_embedding = _single_layer("fraction embedding", net.tau_embedding)
        head = _relu_stack("head", net.head, with_output_layer=True)
    except _NotCovered as reason:
        return str(reason)
    layers = [*encoders, *torso, tau_embedding, *head]
    if any(layer.bias is None for layer in layers):
        return "a Linear layer has no bias"
    parameters = list(net.parameters())
    if len(parameters) != 2 * len(layers):
        return "the network has parameters outside its Linear layers"
    if any(p.dtype != th.float32 or not p.requires_grad for p in parameters):
        return "a parameter is not float32 or does not require a gradient"
    return ExplicitBackward(net, encoders, torso, tau_embedding, head, compile=compile)


class _Shape(NamedTuple):
    """How many layers of each part the flat weight list holds, and the observation's entity widths."""

    encoder_sizes: tuple[int, ...]  # empty without encoders
    n_torso: int
    n_head: int


Weights = list[tuple[th.Tensor, th.Tensor]]  # (weight, bias) of every Linear: encoders, torso, fraction embedding, head


class UpdateSettings(NamedTuple):
    """The settings of IQN's update that :meth:`ExplicitBackward.update` reads (constants of a compiled update)."""

    kappa: float
    n_tau_target: int
    target_mode: str  # "per_tau_max" or "greedy" (see :func:`~sb3_guider.iqn.utils.td_targets`)
    max_grad_norm: float | None


class _ForwardPass(NamedTuple):
    """The outputs of one forward pass and the activations its backward pass reads."""

    quantiles: th.Tensor  # (batch_size * n_tau, n_actions)
    encoder_inputs: list[th.Tensor]  # the observation's entity parts (the whole observation without encoders)
    encoder_outputs: list[th.Tensor]
    torso_activations: list[th.Tensor]  # the input of every torso layer, then ψ(s): (batch_size, width)
    cos: th.Tensor  # cos(π i τ), (batch_size * n_tau, n_cos)
    tau_embedding: th.Tensor  # φ(τ), (batch_size * n_tau, embedding_dim)
    head_activations: list[th.Tensor]  # the input of every head layer: (batch_size * n_tau, width)


def _linear_relu(layer: tuple[th.Tensor, th.Tensor], x: th.Tensor) -> th.Tensor:
    weight, bias = layer
    return th.addmm(bias, x, weight.t()).relu_()


def _forward(
    shape: _Shape,
    weights: Weights,
    features: th.Tensor,
    taus: th.Tensor,
    cos_frequencies: th.Tensor,
    keep_activations: bool = True,
    mean_over_taus: bool = False,
) -> _ForwardPass:
    """
    The quantiles of ``features`` (the preprocessed, flattened observations) at ``taus`` ``(batch_size, n_tau)``, with
    every activation the backward pass needs (only the last of each part without ``keep_activations``: a forward
    pass alone then frees each activation once the next layer has read it, as a module forward under no_grad does,
    and multiplies ``ψ(s)`` into ``φ(τ)`` in place). Without ``keep_activations``, ``taus`` may also be one row
    ``(1, n_tau)`` for every sample: the fractions are then embedded once, as the module does.

    :param mean_over_taus: Return the mean of the quantiles over the fractions, ``(batch_size, n_actions)``, instead
        (the output layer is affine, so it is applied once to the mean of its inputs: one product of ``batch_size``
        rows instead of ``batch_size * n_tau`` and no mean over the outputs)
    """
    batch_size, (tau_rows, n_tau) = features.shape[0], taus.shape  # tau_rows: batch_size, or 1 without activations
    n_encoders = len(shape.encoder_sizes)
    if n_encoders:
        inputs = list(features.split(list(shape.encoder_sizes), dim=1))
        encoded = [_linear_relu(layer, x) for layer, x in zip(weights[:n_encoders], inputs, strict=True)]
        features = th.cat(encoded, dim=1)  # (batch_size, sum of encoder widths)
    else:
        inputs, encoded = [features], []
    torso_activations = [features]
    for layer in weights[n_encoders : n_encoders + shape.n_torso]:
        output = _linear_relu(layer, torso_activations[-1])
        torso_activations = [*torso_activations, output] if keep_activations else [output]
    state_embedding = torso_activations[-1]  # (batch_size, embedding_dim)
    cos = (taus.unsqueeze(-1) * cos_frequencies).cos_().view(tau_rows * n_tau, -1)  # (tau_rows * n_tau, n_cos)
    tau_embedding = _linear_relu(weights[n_encoders + shape.n_torso], cos)  # (tau_rows * n_tau, embedding_dim)
    tau_embeddings = tau_embedding.view(tau_rows, n_tau, -1)  # (tau_rows, n_tau, embedding_dim)
    if keep_activations or tau_rows != batch_size:  # (the backward pass reads φ(τ); one row broadcasts)
        hidden = state_embedding.unsqueeze(1) * tau_embeddings  # (batch_size, n_tau, embedding_dim)
    else:
        hidden = tau_embeddings.mul_(state_embedding.unsqueeze(1))
    head_activations = [hidden.view(batch_size * n_tau, -1)]
    head = weights[len(weights) - shape.n_head :]
    for layer in head[:-1]:
        output = _linear_relu(layer, head_activations[-1])
        head_activations = [*head_activations, output] if keep_activations else [output]
    weight, bias = head[-1]
    last = head_activations[-1]  # (batch_size * n_tau, width)
    if mean_over_taus:
        last = last.view(batch_size, n_tau, -1).mean(dim=1)  # (batch_size, width)
    quantiles = th.addmm(bias, last, weight.t())  # (batch_size * n_tau, n_actions), or (batch_size, n_actions)
    return _ForwardPass(quantiles, inputs, encoded, torso_activations, cos, tau_embedding, head_activations)


def _quantiles(shape: _Shape, weights: Weights, features: th.Tensor, taus: th.Tensor, cos_frequencies: th.Tensor) -> th.Tensor:
    batch_size, n_tau = features.shape[0], taus.shape[1]  # taus: (batch_size, n_tau) or (1, n_tau)
    forward = _forward(shape, weights, features, taus, cos_frequencies, keep_activations=False)
    return forward.quantiles.view(batch_size, n_tau, -1)


def _mean_quantiles(
    shape: _Shape, weights: Weights, features: th.Tensor, taus: th.Tensor, cos_frequencies: th.Tensor
) -> th.Tensor:
    return _forward(shape, weights, features, taus, cos_frequencies, keep_activations=False, mean_over_taus=True).quantiles


def _layer_gradients(output_grad: th.Tensor, layer_input: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """``(output_gradᵀ · input, Σ_rows output_grad)``: the gradients of a Linear layer's weight and bias."""
    return output_grad.t() @ layer_input, output_grad.sum(dim=0)


def _loss_and_gradients(
    shape: _Shape,
    weights: Weights,
    features: th.Tensor,
    actions: th.Tensor,
    taus: th.Tensor,
    target_quantiles: th.Tensor,
    kappa: float,
    cos_frequencies: th.Tensor,
) -> tuple[th.Tensor, Weights]:
    """The loss of :meth:`ExplicitBackward.loss_and_gradients` and the gradient of every (weight, bias) pair."""
    batch_size, n_tau = taus.shape
    n_target_tau = target_quantiles.shape[1]
    forward = _forward(shape, weights, features, taus, cos_frequencies)
    index = actions.long().view(-1, 1).repeat_interleave(n_tau, dim=0)  # (batch_size * n_tau, 1)
    current = forward.quantiles.gather(1, index).view(batch_size, n_tau)  # θ_i, (batch_size, n_tau)

    difference = current.unsqueeze(-1) - target_quantiles.unsqueeze(1)  # θ_i − y_j, (batch_size, n_tau, n_target)
    tau = taus.unsqueeze(-1)  # (batch_size, n_tau, 1)
    weight = th.where(difference > 0, 1.0 - tau, tau)  # |τ_i − 1{y_j < θ_i}|
    scale = 1.0 / (kappa * n_target_tau * batch_size)
    huber = th.nn.functional.huber_loss(difference, th.zeros_like(difference), reduction="none", delta=kappa)
    loss = (weight * huber).sum() * scale
    current_grad = (weight * difference.clamp(-kappa, kappa)).sum(dim=-1) * scale  # (batch_size, n_tau)

    n_encoders = len(shape.encoder_sizes)
    gradients: Weights = [None] * len(weights)  # type: ignore[list-item]  # filled from the last layer back
    position = len(weights) - 1
    # Head: only the taken action's output has a gradient
    grad = th.zeros_like(forward.quantiles).scatter(1, index, current_grad.view(-1, 1))  # (batch_size * n_tau, n_actions)
    gradients[position] = _layer_gradients(grad, forward.head_activations[-1])
    grad = grad @ weights[position][0]  # (batch_size * n_tau, width)
    for layer_input, output in reversed(list(zip(forward.head_activations[:-1], forward.head_activations[1:], strict=True))):
        position -= 1
        grad = _threshold_backward(grad, output, 0.0)
        gradients[position] = _layer_gradients(grad, layer_input)
        grad = grad @ weights[position][0]
    # Hadamard product ψ(s) ⊙ φ(τ)
    grad = grad.view(batch_size, n_tau, -1)  # (batch_size, n_tau, embedding_dim)
    state_embedding = forward.torso_activations[-1]
    state_grad = (grad * forward.tau_embedding.view(batch_size, n_tau, -1)).sum(dim=1)  # (batch_size, embedding_dim)
    tau_grad = (grad * state_embedding.unsqueeze(1)).view(batch_size * n_tau, -1)
    position -= 1
    gradients[position] = _layer_gradients(_threshold_backward(tau_grad, forward.tau_embedding, 0.0), forward.cos)
    # Torso, then the encoders (the first layer that reads the observation needs no input gradient)
    grad = state_grad
    for depth in range(shape.n_torso - 1, -1, -1):
        position -= 1
        grad = _threshold_backward(grad, forward.torso_activations[depth + 1], 0.0)
        gradients[position] = _layer_gradients(grad, forward.torso_activations[depth])
        if depth > 0 or n_encoders:
            grad = grad @ weights[position][0]
    if n_encoders:
        widths = [weights[k][0].shape[0] for k in range(n_encoders)]
        parts = zip(forward.encoder_inputs, forward.encoder_outputs, grad.split(widths, dim=1), strict=True)
        for k, (layer_input, output, part) in enumerate(parts):
            gradients[k] = _layer_gradients(_threshold_backward(part, output, 0.0), layer_input)
    return loss, gradients


class AdamState(NamedTuple):
    """
    ``th.optim.Adam``'s state for the (weight, bias) pair of every layer, as the optimizer holds it (the tensors are
    its own, updated in place), and its settings.
    """

    exp_avgs: Weights
    exp_avg_sqs: Weights
    steps: th.Tensor  # (n_parameters,): every parameter's step count, all equal; each state["step"] is a view of it
    lr: float
    betas: tuple[float, float]
    eps: float

    def step_scalars(self, n_steps: int = 1) -> th.Tensor:
        """
        ``(lr / (1 − β1^t), sqrt(1 − β2^t))`` for each of the coming ``n_steps`` steps ``t``, shape ``(n_steps, 2)``,
        computed as ``th.optim.Adam`` does (in Python floats). A tensor, so that neither the step count nor a
        learning-rate schedule recompiles the update, and computed here because inside the compiled update the powers
        would be recomputed for every 16 elements of every parameter.
        """
        first = float(self.steps[0]) + 1
        beta1, beta2 = self.betas
        return th.tensor(
            [[self.lr / (1 - beta1**step), (1 - beta2**step) ** 0.5] for step in (first + k for k in range(n_steps))],
            dtype=th.float32,
        )

    def count_step(self, n_steps: int = 1) -> None:
        """Add the ``n_steps`` steps just taken to every parameter's count (one in-place add on the tensor they view)."""
        self.steps.add_(n_steps)


def _step_counts(states: list[dict[str, Any]]) -> th.Tensor:
    """
    One tensor of the step counts in ``states`` (in their order), ``state["step"]`` becoming views of it, so that
    counting a step is one add instead of one per parameter (18 us per update for 14 parameters). ``th.optim.Adam``
    reads and adds to the views in place as to its own 0-d tensors; a loaded state dict brings separate tensors,
    which are gathered again here.
    """
    steps = [state["step"] for state in states]
    base = steps[0]._base
    if (
        base is not None
        and base.shape == (len(steps),)
        and all(step._base is base and step.storage_offset() - base.storage_offset() == k for k, step in enumerate(steps))
    ):
        return base
    base = th.stack([step.detach() for step in steps])  # (n_parameters,)
    for k, state in enumerate(states):
        state["step"] = base[k]
    return base


_ADAM_STATE_KEYS = {"step", "exp_avg", "exp_avg_sq"}


def adam_state_for(optimizer: th.optim.Optimizer, parameters: list[nn.Parameter]) -> AdamState | str:
    """
    The state of ``optimizer`` for ``parameters``, creating it as Adam does at its first step, or a sentence saying
    why :func:`_clip_and_adam` would not do what ``optimizer.step()`` does. Called once per ``train()`` round (~15 us).

    :param optimizer: The online network's optimizer
    :param parameters: The online network's parameters, weight and bias of every layer
        (:attr:`ExplicitBackward.parameters`)
    """
    if type(optimizer) is not th.optim.Adam:
        return f"the optimizer is {type(optimizer).__name__}, not Adam"
    if len(optimizer.param_groups) != 1:
        return "the optimizer has more than one parameter group"
    group = optimizer.param_groups[0]
    if len(group["params"]) != len(parameters) or {id(p) for p in group["params"]} != {id(p) for p in parameters}:
        return "the optimizer's parameters are not the online network's"
    options = [key for key in ("weight_decay", "amsgrad", "maximize", "differentiable") if group[key]]
    if options:
        return f"the optimizer sets {', '.join(options)}"
    states = [optimizer.state[parameter] for parameter in parameters]
    if not any(states):  # Adam's first step creates its state
        step_device = None if group["fused"] or group["capturable"] else "cpu"  # where th.optim.Adam keeps it
        for parameter, state in zip(parameters, states, strict=True):
            state["step"] = th.zeros((), dtype=th.float32, device=step_device or parameter.device)
            state["exp_avg"] = th.zeros_like(parameter, memory_format=th.preserve_format)
            state["exp_avg_sq"] = th.zeros_like(parameter, memory_format=th.preserve_format)
    if not all(state.keys() == _ADAM_STATE_KEYS for state in states):
        return "the optimizer's state is not Adam's for every parameter"
    steps = _step_counts(states)
    counts = steps.tolist()  # (in Python: a third of the time of a comparison of tensors)
    if counts.count(counts[0]) != len(counts):
        return "the optimizer's parameters have taken different numbers of steps"
    moments = [[state[key] for state in states] for key in ("exp_avg", "exp_avg_sq")]
    return AdamState(
        exp_avgs=list(zip(moments[0][::2], moments[0][1::2], strict=True)),
        exp_avg_sqs=list(zip(moments[1][::2], moments[1][1::2], strict=True)),
        steps=steps,
        lr=float(group["lr"]),
        betas=(float(group["betas"][0]), float(group["betas"][1])),
        eps=float(group["eps"]),
    )


def _clip_and_adam(
    weights: Weights, gradients: Weights, adam: AdamState, step_scalars: th.Tensor, max_grad_norm: float | None
) -> None:
    """
    ``clip_grad_norm_(max_grad_norm)`` then ``th.optim.Adam.step()`` (no weight decay, no AMSGrad), in place on the
    weights and ``adam``'s moments: the formulas of ``th.optim.Adam``'s single-tensor loop. The caller counts the
    step (:meth:`AdamState.count_step`).

    :param step_scalars: One row of :meth:`AdamState.step_scalars`, shape ``(2,)``
    """
    parameters = [tensor for pair in weights for tensor in pair]
    grads = [tensor for pair in gradients for tensor in pair]
    if max_grad_norm is not None:
        total_norm = th.linalg.vector_norm(th.stack([th.linalg.vector_norm(grad) for grad in grads]))
        coefficient = th.clamp(max_grad_norm / (total_norm + 1e-6), max=1.0)
        grads = [grad * coefficient for grad in grads]
    beta1, beta2 = adam.betas
    step_size, bias_correction2_sqrt = step_scalars[0], step_scalars[1]
    exp_avgs = [tensor for pair in adam.exp_avgs for tensor in pair]
    exp_avg_sqs = [tensor for pair in adam.exp_avg_sqs for tensor in pair]
    for parameter, grad, exp_avg, exp_avg_sq in zip(parameters, grads, exp_avgs, exp_avg_sqs, strict=True):
        exp_avg.lerp_(grad, 1 - beta1)
        exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        denominator = exp_avg_sq.sqrt() / bias_correction2_sqrt + adam.eps
        parameter.sub_(step_size * exp_avg / denominator)


def _update(
    shape: _Shape,
    weights: Weights,
    features: th.Tensor,
    actions: th.Tensor,
    taus: th.Tensor,
    target_weights: Weights,
    next_features: th.Tensor,
    target_taus: th.Tensor,
    rewards: th.Tensor,
    dones: th.Tensor,
    discounts: th.Tensor | float,
    settings: UpdateSettings,
    adam: AdamState,
    step_scalars: th.Tensor,
    cos_frequencies: th.Tensor,
) -> th.Tensor:
    """One whole gradient step of :meth:`ExplicitBackward.update`; returns the loss."""
    # (both networks read the online network's cos_frequencies: a fixed buffer, π·i, equal in the two)
    next_quantiles = _quantiles(shape, target_weights, next_features, target_taus, cos_frequencies)
    targets = td_targets(next_quantiles, rewards, dones, discounts, settings.n_tau_target, settings.target_mode)
    loss, gradients = _loss_and_gradients(shape, weights, features, actions, taus, targets, settings.kappa, cos_frequencies)
    _clip_and_adam(weights, gradients, adam, step_scalars, settings.max_grad_norm)
    return loss


_EAGER_PASSES: dict[str, Callable[..., Any]] = {
    "quantiles": _quantiles,
    "mean_quantiles": _mean_quantiles,
    "loss": _loss_and_gradients,
    "update": _update,
}


class ExplicitBackward:
    """
    Forward pass (no autograd) and hand-written backward pass of one :class:`ImplicitQuantileNetwork` of ReLU layers.
    Build it with :func:`explicit_backward_for`, which checks the network's structure.

    The passes (:meth:`quantiles`, :meth:`loss_and_gradients` and the whole gradient step :meth:`update`) are
    functions of the layers' tensors, so ``compile=True`` can hand them to ``torch.compile`` (Inductor fuses the
    elementwise work between the matrix products into a few loops); that needs a C++ compiler and a few seconds at the
    first update. If compiling fails, a warning says why and the passes run eagerly.

    :param net: The network
    :param encoders: ``MultiRobotExtractor``'s entity encoders (empty for ``FlattenExtractor``)
    :param torso: The torso's Linear layers (each followed by ReLU)
    :param tau_embedding: The fraction embedding's Linear layer (followed by ReLU)
    :param head: The head's Linear layers (ReLU after all but the last)
    :param compile: Run the passes through ``torch.compile``
    """

    def __init__(
        self,
        net: ImplicitQuantileNetwork,
        encoders: list[nn.Linear],
        torso: list[nn.Linear],
        tau_embedding: nn.Linear,
        head: list[nn.Linear],
        compile: bool = False,
    ) -> None:
        self.net = net
        extractor = net.features_extractor
        encoder_sizes = tuple(extractor.sizes) if isinstance(extractor, MultiRobotExtractor) else ()
        self.shape = _Shape(encoder_sizes, len(torso), len(head))
        self.layers = [*encoders, *torso, tau_embedding, *head]
        self._weights: Weights = [(layer.weight, layer.bias) for layer in self.layers]
        #: Weight and bias of every layer, in the order of :attr:`layers`
        self.parameters: list[nn.Parameter] = [parameter for pair in self._weights for parameter in pair]  # type: ignore[misc]
        # No size asserts: Dynamo's guards already check every input's size and stride (~3 % of a batch-32 update).
        # A C++ wrapper: the compiled code's ~60 kernel and product calls are made from C++, not Python (~5 % of a
        # batch-32 update; the same compile time)
        options: dict[str, Any] = {"size_asserts": False, "cpp_wrapper": True}
        self._passes = {
            name: th.compile(fn, dynamic=False, options=options) if compile else fn for name, fn in _EAGER_PASSES.items()
        }

    def weights(self) -> Weights:
        """
        The (weight, bias) of every layer: the parameters themselves (the passes run without autograd, and
        :meth:`update` steps them in place). Listed once: a layer or parameter replaced later makes a new
        :class:`ExplicitBackward` (``FastUpdates._explicit_passes``), and ``.data`` replaced in place keeps the objects.
        """
        return self._weights

    def _run(self, name: str, *args: Any) -> Any:
        """A pass, compiled if asked; a pass that fails to compile warns and runs eagerly from then on."""
        weights = self.weights()
        cos_frequencies = self.net.cos_frequencies
        function = self._passes[name]
        try:
            return function(self.shape, weights, *args, cos_frequencies)
        except Exception as error:  # torch.compile's failures (no C++ compiler, an unsupported build) vary by platform
            eager = _EAGER_PASSES[name]
            if function is eager:  # not a compile failure
                raise
            warnings.warn(f"torch.compile of the IQN update failed, running it eagerly: {error}", stacklevel=3)
            self._passes[name] = eager
            return eager(self.shape, weights, *args, cos_frequencies)  # (nothing was updated: compiling comes first)

    def _features(self, obs: PyTorchObs) -> th.Tensor:
        net = self.net
        observations = preprocess_obs(obs, net.observation_space, net.normalize_images)
        assert isinstance(observations, th.Tensor)  # no Dict spaces: explicit_backward_for covers no CombinedExtractor
        return th.flatten(observations, start_dim=1)

    @th.no_grad()
    def quantiles(self, obs: PyTorchObs, taus: th.Tensor) -> th.Tensor:
        """
        ``net(obs, taus)`` without autograd.

        :param obs: Observations, batch of ``batch_size``
        :param taus: Fractions, shape ``(batch_size, n_tau)``, or ``(1, n_tau)`` for every sample (embedded once)
        :return: The quantiles, shape ``(batch_size, n_tau, n_actions)``
        """
        batch_size = _batch_size(obs)
        if taus.ndim != 2 or taus.shape[0] not in (1, batch_size):
            raise ValueError(f"taus must have shape ({batch_size}, n_tau) or (1, n_tau), got {tuple(taus.shape)}")
        return self._run("quantiles", self._features(obs), taus)

    @th.no_grad()
    def mean_quantiles(self, obs: PyTorchObs, taus: th.Tensor) -> th.Tensor:
        """
        ``net(obs, taus).mean(dim=1)`` without autograd (the same value up to rounding: the output layer is applied
        to the mean of its inputs over the fractions, see :func:`_forward`).

        :param obs: Observations, batch of ``batch_size``
        :param taus: Fractions, shape ``(batch_size, n_tau)``, or ``(1, n_tau)`` for every sample (embedded once)
        :return: The mean over the fractions of every action's quantiles, shape ``(batch_size, n_actions)``
        """
        batch_size = _batch_size(obs)
        if taus.ndim != 2 or taus.shape[0] not in (1, batch_size):
            raise ValueError(f"taus must have shape ({batch_size}, n_tau) or (1, n_tau), got {tuple(taus.shape)}")
        return self._run("mean_quantiles", self._features(obs), taus)

    @th.no_grad()
    def loss_and_gradients(
        self, obs: PyTorchObs, actions: th.Tensor, taus: th.Tensor, target_quantiles: th.Tensor, kappa: float
    ) -> th.Tensor:
        """
        The quantile Huber loss of :func:`~sb3_guider.iqn.utils.quantile_huber_loss` (``reduction="mean"``) of the
        network's quantiles of ``actions`` at ``taus`` against ``target_quantiles``; its gradient is written into the
        ``.grad`` of every parameter (replacing what was there: no ``zero_grad`` needed).

        :param obs: Observations, batch of ``batch_size``
        :param actions: Actions taken, shape ``(batch_size, 1)``
        :param taus: Fractions of the online network, shape ``(batch_size, n_tau)``
        :param target_quantiles: TD targets, shape ``(batch_size, n_target_tau)``
        :param kappa: Huber threshold
        :return: The loss (a scalar tensor)
        """
        loss, gradients = self._run("loss", self._features(obs), actions, taus, target_quantiles, float(kappa))
        for layer, (weight_grad, bias_grad) in zip(self.layers, gradients, strict=True):
            for parameter, grad in ((layer.weight, weight_grad), (layer.bias, bias_grad)):
                if parameter.grad is None:
                    parameter.grad = grad
                else:  # in place: the learner process's flat parameters keep their gradients as views of one tensor
                    parameter.grad.copy_(grad)
        return loss

    @th.no_grad()
    def update(
        self,
        obs: PyTorchObs,
        actions: th.Tensor,
        taus: th.Tensor,
        target: ExplicitBackward,
        next_obs: PyTorchObs,
        target_taus: th.Tensor,
        rewards: th.Tensor,
        dones: th.Tensor,
        discounts: th.Tensor | float,
        settings: UpdateSettings,
        adam: AdamState,
        n_steps: int = 1,
    ) -> th.Tensor:
        """
        ``n_steps`` whole gradient steps, one after the other, on ``n_steps`` batches of ``batch_size`` stacked along
        the first dimension of every input (step ``k`` reads rows ``k * batch_size`` to ``(k + 1) * batch_size``).
        A step: the TD targets from ``target``'s network (:func:`~sb3_guider.iqn.utils.td_targets`), the loss and
        gradient of :meth:`loss_and_gradients`, gradient norm clipping and Adam's step, updating the parameters and
        ``adam``'s tensors in place. Compiled (``compile=True``), the elementwise work of a step fuses into a few loops
        between the matrix products and nothing runs in Python between them; the observations of all the steps are
        preprocessed and Adam's step scalars computed before the first, so that between two steps there is only the
        next call (what runs between two compiled steps costs far more than alone: see ``docs/performance.md``,
        "Where a compiled step goes"). The gradients are not written into ``.grad``.

        :param obs: Observations, ``n_steps * batch_size`` of them
        :param actions: Actions taken, shape ``(n_steps * batch_size, 1)``
        :param taus: Fractions of the online network, shape ``(n_steps * batch_size, n_tau)``
        :param target: The target network's passes
        :param next_obs: Next observations
        :param target_taus: Fractions of the target network (see :func:`~sb3_guider.iqn.utils.td_targets`)
        :param rewards: Rewards, shape ``(n_steps * batch_size, 1)``
        :param dones: Termination flags, shape ``(n_steps * batch_size, 1)``
        :param discounts: ``gamma``, or one discount per sample, shape ``(n_steps * batch_size, 1)``
        :param settings: The update's settings
        :param adam: The optimizer's state, from :func:`adam_state_for`
        :param n_steps: The number of steps
        :return: The loss of every step, shape ``(n_steps,)``
        """
        n_rows = taus.shape[0]
        if n_steps < 1 or n_rows % n_steps:
            raise ValueError(f"{n_rows} rows do not split into n_steps={n_steps} equal batches")
        batch_size = n_rows // n_steps
        target_weights = target.weights()

        def per_step(tensor: th.Tensor) -> tuple[th.Tensor, ...]:
            return (tensor,) if n_steps == 1 else tensor.split(batch_size)  # (a round of one step takes no views)

        per_step_discounts = per_step(discounts) if isinstance(discounts, th.Tensor) else (discounts,) * n_steps
        steps = zip(
            per_step(self._features(obs)), per_step(actions), per_step(taus), per_step(target._features(next_obs)),
            per_step(target_taus), per_step(rewards), per_step(dones), per_step_discounts, adam.step_scalars(n_steps),
            strict=True,
        )  # fmt: skip
        losses = []
        try:
            for step in steps:
                features, step_actions, step_taus, next_features, step_target_taus, *transition, step_scalars = step
                loss = self._run(
                    "update", features, step_actions, step_taus, target_weights, next_features, step_target_taus,
                    *transition, settings, adam, step_scalars,
                )  # fmt: skip
                losses.append(loss)
        finally:  # (the steps taken count, even if a later one failed)
            adam.count_step(len(losses))
        return losses[0].view(1) if n_steps == 1 else th.stack(losses)
