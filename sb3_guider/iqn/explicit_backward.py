"""
The IQN update of a ReLU quantile network with its backward pass written out (``IQN(..., explicit_backward=True)``).

A batch-32 update of Lin et al.'s network is ~90 M multiply-adds in a dozen matrix products, which one CPU core does
in ~1.3-1.5 ms; through autograd the update took ~3.5-4 ms, the rest being the dispatch of some hundred small
operators, autograd's graph and the elementwise work around the products. :class:`ExplicitBackward` runs the same
arithmetic without autograd: one ``addmm`` + in-place ReLU per layer forward, and per layer backward the ReLU mask
(``threshold_backward``, the operator autograd itself uses), the weight gradient and the bias gradient written straight
into the parameters' ``.grad`` (``out=``), and the input gradient. The quantile Huber loss's gradient with respect to
the chosen quantiles is the closed form ``Σ_j w_ij · clamp(θ_i − y_j, −κ, κ) / (κ N' B)``. The gradients equal
autograd's (same products in the same order; ``tests/iqn/test_explicit_backward.py`` compares them).

It covers the networks the policies build by default: an :class:`~sb3_guider.iqn.policies.ImplicitQuantileNetwork`
whose features extractor is :class:`~sb3_guider.iqn.policies.MultiRobotExtractor` (ReLU encoders) or SB3's
``FlattenExtractor``, whose torso and head are ``create_mlp`` stacks of biased ``Linear`` layers with ReLU, on float32
parameters that all require gradients. :func:`explicit_backward_for` says why another network is not covered, and
IQN then trains it through autograd as before.
"""

from __future__ import annotations

from typing import NamedTuple

import torch as th
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_guider.iqn.policies import ImplicitQuantileNetwork, MultiRobotExtractor, _batch_size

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


def explicit_backward_for(net: nn.Module) -> ExplicitBackward | str:
    """
    :param net: A quantile network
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
    return ExplicitBackward(net, encoders, torso, tau_embedding, head)


class _ForwardPass(NamedTuple):
    """The outputs of one forward pass and the activations its backward pass reads."""

    quantiles: th.Tensor  # (batch_size * n_tau, n_actions)
    encoder_inputs: list[th.Tensor]  # the observation's entity parts (the whole observation without encoders)
    encoder_outputs: list[th.Tensor]
    torso_activations: list[th.Tensor]  # the input of every torso layer, then ψ(s): (batch_size, width)
    cos: th.Tensor  # cos(π i τ), (batch_size * n_tau, n_cos)
    tau_embedding: th.Tensor  # φ(τ), (batch_size * n_tau, embedding_dim)
    head_activations: list[th.Tensor]  # the input of every head layer: (batch_size * n_tau, width)


class ExplicitBackward:
    """
    Forward pass (no autograd) and hand-written backward pass of one :class:`ImplicitQuantileNetwork` of ReLU layers.
    Build it with :func:`explicit_backward_for`, which checks the network's structure.

    :param net: The network
    :param encoders: ``MultiRobotExtractor``'s entity encoders (empty for ``FlattenExtractor``)
    :param torso: The torso's Linear layers (each followed by ReLU)
    :param tau_embedding: The fraction embedding's Linear layer (followed by ReLU)
    :param head: The head's Linear layers (ReLU after all but the last)
    """

    def __init__(
        self,
        net: ImplicitQuantileNetwork,
        encoders: list[nn.Linear],
        torso: list[nn.Linear],
        tau_embedding: nn.Linear,
        head: list[nn.Linear],
    ) -> None:
        self.net = net
        self.encoders = encoders
        extractor = net.features_extractor
        self.encoder_sizes = list(extractor.sizes) if isinstance(extractor, MultiRobotExtractor) else []
        self.torso = torso
        self.tau_embedding = tau_embedding
        self.head = head
        self.parameters = list(net.parameters())

    def _forward(self, obs: PyTorchObs, taus: th.Tensor) -> _ForwardPass:
        """The quantiles, with every activation the backward pass needs."""
        net = self.net
        observations = preprocess_obs(obs, net.observation_space, net.normalize_images)
        assert isinstance(observations, th.Tensor)  # no Dict spaces: explicit_backward_for covers no CombinedExtractor
        features = th.flatten(observations, start_dim=1)
        batch_size, n_tau = taus.shape
        if self.encoders:  # (batch_size, sum of encoder widths)
            inputs = list(features.split(self.encoder_sizes, dim=1))
            encoded = [th.addmm(lin.bias, x, lin.weight.t()).relu_() for lin, x in zip(self.encoders, inputs, strict=True)]
            features = th.cat(encoded, dim=1)
        else:
            inputs, encoded = [features], []
        torso_activations = [features]
        for layer in self.torso:
            torso_activations.append(th.addmm(layer.bias, torso_activations[-1], layer.weight.t()).relu_())
        state_embedding = torso_activations[-1]  # (batch_size, embedding_dim)
        cos = th.cos(taus.unsqueeze(-1) * net.cos_frequencies).view(batch_size * n_tau, -1)  # (batch_size * n_tau, n_cos)
        layer = self.tau_embedding
        tau_embedding = th.addmm(layer.bias, cos, layer.weight.t()).relu_()  # (batch_size * n_tau, embedding_dim)
        hidden = state_embedding.unsqueeze(1) * tau_embedding.view(batch_size, n_tau, -1)  # (batch_size, n_tau, dim)
        head_activations = [hidden.view(batch_size * n_tau, -1)]
        for layer in self.head[:-1]:
            head_activations.append(th.addmm(layer.bias, head_activations[-1], layer.weight.t()).relu_())
        last = self.head[-1]
        quantiles = th.addmm(last.bias, head_activations[-1], last.weight.t())  # (batch_size * n_tau, n_actions)
        return _ForwardPass(quantiles, inputs, encoded, torso_activations, cos, tau_embedding, head_activations)

    @th.no_grad()
    def quantiles(self, obs: PyTorchObs, taus: th.Tensor) -> th.Tensor:
        """
        ``net(obs, taus)`` without autograd.

        :param obs: Observations, batch of ``batch_size``
        :param taus: Fractions, shape ``(batch_size, n_tau)`` or ``(1, n_tau)``
        :return: The quantiles, shape ``(batch_size, n_tau, n_actions)``
        """
        batch_size = _batch_size(obs)
        if taus.ndim != 2 or taus.shape[0] not in (1, batch_size):
            raise ValueError(f"taus must have shape ({batch_size}, n_tau) or (1, n_tau), got {tuple(taus.shape)}")
        taus = taus.expand(batch_size, -1)
        return self._forward(obs, taus).quantiles.view(batch_size, taus.shape[1], -1)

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
        batch_size, n_tau = taus.shape
        n_target_tau = target_quantiles.shape[1]
        forward = self._forward(obs, taus)
        quantiles, head_activations, torso_activations = forward.quantiles, forward.head_activations, forward.torso_activations
        tau_embedding = forward.tau_embedding
        index = actions.long().view(-1, 1).repeat_interleave(n_tau, dim=0)  # (batch_size * n_tau, 1)
        current = quantiles.gather(1, index).view(batch_size, n_tau)  # θ_i, (batch_size, n_tau)

        difference = current.unsqueeze(-1) - target_quantiles.unsqueeze(1)  # θ_i − y_j, (batch_size, n_tau, n_target)
        tau = taus.unsqueeze(-1)  # (batch_size, n_tau, 1)
        weight = th.where(difference > 0, 1.0 - tau, tau)  # |τ_i − 1{y_j < θ_i}|
        scale = 1.0 / (kappa * n_target_tau * batch_size)
        huber = th.nn.functional.huber_loss(difference, th.zeros_like(difference), reduction="none", delta=kappa)
        loss = (weight * huber).sum() * scale
        current_grad = (weight * difference.clamp(-kappa, kappa)).sum(dim=-1).mul_(scale)  # (batch_size, n_tau)

        # Head: only the taken action's output has a gradient
        grad = th.zeros_like(quantiles).scatter_(1, index, current_grad.view(-1, 1))  # (batch_size * n_tau, n_actions)
        last = self.head[-1]
        self._write_gradients(last, grad, head_activations[-1])
        grad = grad @ last.weight  # (batch_size * n_tau, width)
        for layer, layer_input, output in reversed(
            list(zip(self.head[:-1], head_activations[:-1], head_activations[1:], strict=True))
        ):
            grad = _threshold_backward(grad, output, 0.0)
            self._write_gradients(layer, grad, layer_input)
            grad = grad @ layer.weight
        # Hadamard product ψ(s) ⊙ φ(τ)
        grad = grad.view(batch_size, n_tau, -1)  # (batch_size, n_tau, embedding_dim)
        state_embedding = torso_activations[-1]
        state_grad = (grad * tau_embedding.view(batch_size, n_tau, -1)).sum(dim=1)  # (batch_size, embedding_dim)
        tau_grad = grad.mul_(state_embedding.unsqueeze(1)).view(batch_size * n_tau, -1)  # in place: one buffer less
        tau_grad = _threshold_backward(tau_grad, tau_embedding, 0.0)
        self._write_gradients(self.tau_embedding, tau_grad, forward.cos)
        # Torso, then the encoders (the first layer that reads the observation needs no input gradient)
        grad = state_grad
        for position in range(len(self.torso) - 1, -1, -1):
            layer = self.torso[position]
            grad = _threshold_backward(grad, torso_activations[position + 1], 0.0)
            self._write_gradients(layer, grad, torso_activations[position])
            if position > 0 or self.encoders:
                grad = grad @ layer.weight
        if self.encoders:
            widths = [layer.out_features for layer in self.encoders]
            for layer, layer_input, output, part in zip(
                self.encoders, forward.encoder_inputs, forward.encoder_outputs, grad.split(widths, dim=1), strict=True
            ):
                part = _threshold_backward(part, output, 0.0)
                self._write_gradients(layer, part, layer_input)
        return loss

    @staticmethod
    def _write_gradients(layer: nn.Linear, output_grad: th.Tensor, layer_input: th.Tensor) -> None:
        """``W.grad = output_gradᵀ · input``, ``b.grad = Σ_rows output_grad``, written in place."""
        weight, bias = layer.weight, layer.bias
        if weight.grad is None:
            weight.grad = th.empty_like(weight)
        if bias.grad is None:
            bias.grad = th.empty_like(bias)
        th.mm(output_grad.t(), layer_input, out=weight.grad)
        th.sum(output_grad, dim=0, out=bias.grad)
