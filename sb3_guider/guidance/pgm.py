"""Policy Guidance Model (GUIDER Fig. 3): a small transformer over entity tokens with a fine and a coarse head.

Tokens: one *self* token (goal and own velocity), one per obstacle slot and one per robot slot; padding slots are
masked out of attention. The encoder output of the self token feeds two softmax heads: ``p_fine`` over the 9 actions
and ``p_coarse`` over the 3 lateral classes (Right, Straight, Left). :func:`dual_confidence_gate` turns them into the
guidance prior of Eq. 3 (fine if ``max p_fine >= tau_f``, else the coarse broadcast if ``max p_coarse >= tau_c``,
else zero). One file, nanoGPT style: config, model, loss, training, validation.

Loss ("dynamic confidence"): for a label with teacher confidence ``c`` and lateral-class confidence ``c_lat``
(``c_lat = c`` when the teacher gives none), ``w_f = max(c, w_min)`` and ``w_c = max(c_lat, w_min)``;
``L = sum_i [w_f,i CE(p_fine,i, a_i) + coarse_weight * w_c,i CE(p_coarse,i, lat(a_i))] / sum_i w_f,i``.
Confident labels dominate; a label whose throttle is a coin flip but whose turn is clear still teaches the coarse
head. ``w_min`` (default 0.05) keeps low-confidence labels from vanishing entirely.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_guider.guidance.teacher import COARSE_GROUPS, FINE_TO_COARSE, N_COARSE, N_FINE

#: ``branch`` values of :func:`dual_confidence_gate`.
BRANCH_FINE, BRANCH_COARSE, BRANCH_NONE = 0, 1, 2
PGM_FORMAT = "sb3_guider.pgm/1"


@dataclass(frozen=True)
class PGMConfig:
    """
    Architecture, gating and loss settings of the PGM (saved with its weights).

    :param n_obstacle_slots: Obstacle slots of the observation.
    :param n_robot_slots: Robot slots of the observation.
    :param d_model: Token width.
    :param n_heads: Attention heads.
    :param n_layers: Encoder layers.
    :param d_ff: Feed-forward width.
    :param dropout: Dropout in the encoder (training only).
    :param tau_fine: Fine-head acceptance threshold ``tau_f``.
    :param tau_coarse: Coarse-head acceptance threshold ``tau_c``.
    :param distance_scale: Metres per unit of the position features (the sensor range).
    :param speed_scale: m/s per unit of the velocity features.
    :param coarse_weight: Weight of the coarse-head loss.
    :param min_weight: Floor ``w_min`` of the per-label confidence weights.
    :param safety_head: Add the safety head: per-action probability that the action leads to an unavoidable
        collision (trained on the :class:`~sb3_guider.guidance.SimulatorTeacher`'s ``doomed`` labels; it drives the
        collision veto). PGM files written before it existed load without one.
    :param safety_weight: Weight of the safety head's binary cross-entropy in the loss.
    :param safety_pos_weight: Weight of the positive (colliding) labels in that cross-entropy: they are rare.

    Default size: on 12k PlannerTeacher labels (Maritime, IAPF snapshots, 20 epochs, held-out 20 %), d_model 32 with one
    layer matched d_model 64 with two (ungated fine accuracy 0.851 vs 0.851, coarse 0.895 vs 0.900) at 0.18 ms instead
    of 0.66 ms per gated batch of 12 on one CPU thread (``NumpyPGM``), so it is the default.
    """

    n_obstacle_slots: int = 5
    n_robot_slots: int = 5
    d_model: int = 32
    n_heads: int = 4
    n_layers: int = 1
    d_ff: int = 64
    dropout: float = 0.0
    tau_fine: float = 0.8
    tau_coarse: float = 0.8
    distance_scale: float = 15.0
    speed_scale: float = 2.0
    coarse_weight: float = 1.0
    min_weight: float = 0.05
    safety_head: bool = False
    safety_weight: float = 1.0
    safety_pos_weight: float = 1.0

    @property
    def obs_size(self) -> int:
        """Length of the ego observation."""
        return 4 + 3 * self.n_obstacle_slots + 4 * self.n_robot_slots


#: Token features: self ``[gx, gy, vx, vy, log-distance, dir_x, dir_y]``, obstacle ``[x, y, r]``, robot
#: ``[x, y, vx, vy]`` (positions over ``distance_scale``, velocities over ``speed_scale``), zero-filled to 7 columns.
TOKEN_FEATURES = 7


def _token_index(cfg: PGMConfig) -> tuple[np.ndarray, np.ndarray]:
    """
    Gather map from the augmented observation ``[obs, log-distance, dir_x, dir_y, 0]`` to token features.

    :return: ``index (T, TOKEN_FEATURES)`` into the augmented vector and ``type (T,)`` (0 self, 1 obstacle, 2 robot).
    """
    n = cfg.obs_size
    zero = n + 3
    rows = [[0, 1, 2, 3, n, n + 1, n + 2]]
    types = [0]
    for i in range(cfg.n_obstacle_slots):
        b = 4 + 3 * i
        rows.append([b, b + 1, b + 2] + [zero] * (TOKEN_FEATURES - 3))
        types.append(1)
    base = 4 + 3 * cfg.n_obstacle_slots
    for i in range(cfg.n_robot_slots):
        b = base + 4 * i
        rows.append([b, b + 1, b + 2, b + 3] + [zero] * (TOKEN_FEATURES - 4))
        types.append(2)
    return np.asarray(rows, dtype=np.int64), np.asarray(types, dtype=np.int64)


def _feature_scale(cfg: PGMConfig) -> np.ndarray:
    """Per-entry scale ``(obs_size,)``: positions over ``distance_scale``, velocities over ``speed_scale``."""
    scale = np.full(cfg.obs_size, 1.0 / cfg.distance_scale, dtype=np.float32)
    scale[2:4] = 1.0 / cfg.speed_scale
    base = 4 + 3 * cfg.n_obstacle_slots
    scale[4 + 2 : base : 3] = 1.0  # obstacle radii stay in metres (they are ~1)
    for i in range(cfg.n_robot_slots):
        scale[base + 4 * i + 2 : base + 4 * i + 4] = 1.0 / cfg.speed_scale
    return scale


class EncoderBlock(nn.Module):
    """
    Pre-norm transformer block with explicit attention (cheaper than ``nn.TransformerEncoderLayer`` for 11 tokens
    on one CPU thread), GELU (tanh form).

    :param d_model: Token width.
    :param n_heads: Attention heads.
    :param d_ff: Feed-forward width.
    :param dropout: Dropout on the residual branches (training only).
    """

    def __init__(self, d_model: int, n_heads: int, d_ff: int, dropout: float = 0.0) -> None:
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model={d_model} is not divisible by n_heads={n_heads}")
        self.n_heads = n_heads
        self.ln1 = nn.LayerNorm(d_model)
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.ln2 = nn.LayerNorm(d_model)
        self.fc1 = nn.Linear(d_model, d_ff)
        self.fc2 = nn.Linear(d_ff, d_model)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: th.Tensor, mask_bias: th.Tensor, self_only: bool = False) -> th.Tensor:
        """
        :param x: ``(B, T, d)`` tokens.
        :param mask_bias: ``(B, 1, 1, T)`` additive attention bias (``-inf`` on padding).
        :param self_only: Only compute the output of token 0 (the last block: the heads read nothing else).
        :return: ``(B, T, d)``, or ``(B, 1, d)`` with ``self_only``.
        """
        b, t, d = x.shape
        h, hd = self.n_heads, d // self.n_heads
        qkv = self.qkv(self.ln1(x)).view(b, t, 3, h, hd)
        q = qkv[:, :1, 0] if self_only else qkv[:, :, 0]  # (B, Tq, H, hd)
        k, v = qkv[:, :, 1].transpose(1, 2), qkv[:, :, 2].transpose(1, 2)  # (B, H, T, hd)
        att = (q.transpose(1, 2) @ k.transpose(-1, -2)) * hd**-0.5 + mask_bias  # (B, H, Tq, T)
        y = (att.softmax(dim=-1) @ v).transpose(1, 2).reshape(b, q.shape[1], d)  # (B, Tq, d)
        x = (x[:, :1] if self_only else x) + self.drop(self.proj(y))
        return x + self.drop(self.fc2(F.gelu(self.fc1(self.ln2(x)), approximate="tanh")))


class PolicyGuidanceModel(nn.Module):
    """
    The PGM: entity tokenizer, shared transformer encoder, fine head (9) and coarse head (3).

    :param config: Architecture and gating settings.
    """

    token_index: th.Tensor
    token_type: th.Tensor
    feature_scale: th.Tensor
    slot_x: th.Tensor
    fine_to_coarse: th.Tensor

    def __init__(self, config: PGMConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else PGMConfig()
        cfg = self.config
        index, types = _token_index(cfg)
        self.n_tokens = len(types)
        # one embedding per entity type, shared by its slots: the token type is carried by which projection made it
        self.type_weight = nn.Parameter(th.randn(3, TOKEN_FEATURES, cfg.d_model) * TOKEN_FEATURES**-0.5)
        self.type_bias = nn.Parameter(th.zeros(3, cfg.d_model))
        self.blocks = nn.ModuleList(EncoderBlock(cfg.d_model, cfg.n_heads, cfg.d_ff, cfg.dropout) for _ in range(cfg.n_layers))
        self.norm = nn.LayerNorm(cfg.d_model)
        self.fine_head = nn.Linear(cfg.d_model, N_FINE)
        self.coarse_head = nn.Linear(cfg.d_model, N_COARSE)
        # collision is a sharper function of the geometry than a preference: one hidden layer of its own
        self.safety_head = (
            nn.Sequential(nn.Linear(cfg.d_model, cfg.d_ff), nn.GELU(approximate="tanh"), nn.Linear(cfg.d_ff, N_FINE))
            if cfg.safety_head
            else None
        )
        self.register_buffer("token_index", th.as_tensor(index), persistent=False)  # (T, F)
        self.register_buffer("token_type", th.as_tensor(types), persistent=False)  # (T,)
        self.register_buffer("feature_scale", th.as_tensor(_feature_scale(cfg)), persistent=False)  # (obs_size,)
        slot_x = np.concatenate(
            [4 + 3 * np.arange(cfg.n_obstacle_slots), 4 + 3 * cfg.n_obstacle_slots + 4 * np.arange(cfg.n_robot_slots)]
        )
        self.register_buffer("slot_x", th.as_tensor(slot_x), persistent=False)  # (O + R,) x column of each slot
        self.register_buffer("fine_to_coarse", th.as_tensor(FINE_TO_COARSE), persistent=False)

    # ------------------------------------------------------------------ forward

    def tokenize(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Entity tokens and padding mask.

        :param obs: ``(B, obs_size)`` ego observations.
        :return: ``tokens (B, T, d_model)`` with ``T = 1 + O + R`` and ``padding (B, T)`` (True = ignore).
        """
        b = obs.shape[0]
        goal_dist = obs[:, 0:2].norm(dim=-1, keepdim=True)  # (B, 1)
        # far goals matter mostly by direction: a compressed distance and the unit vector
        extra = th.cat(
            [th.log1p(goal_dist) / math.log1p(50.0), obs[:, 0:2] / goal_dist.clamp_min(1e-6), goal_dist * 0], dim=-1
        )
        aug = th.cat([obs * self.feature_scale, extra], dim=-1)  # (B, obs_size + 4)
        feats = aug[:, self.token_index]  # (B, T, F)
        weight = self.type_weight[self.token_type]  # (T, F, d)
        tokens = th.einsum("btf,tfd->btd", feats, weight) + self.type_bias[self.token_type]  # (B, T, d)
        xy = th.stack([obs[:, self.slot_x], obs[:, self.slot_x + 1]], dim=-1).abs()  # (B, O + R, 2)
        pad = (xy < 1e-3).all(dim=-1)  # (B, O + R)
        padding = th.cat([th.zeros(b, 1, dtype=th.bool, device=obs.device), pad], dim=1)  # self token never padded
        return tokens, padding

    def forward(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Logits of the fine and coarse heads.

        :param obs: ``(B, obs_size)``.
        :return: ``fine_logits (B, 9)``, ``coarse_logits (B, 3)``.
        """
        h = self.encode(obs)
        return self.fine_head(h), self.coarse_head(h)

    def safety_logits(self, obs: th.Tensor) -> th.Tensor:
        """
        Logits of the safety head, ``(B, 9)``: per action, the log-odds of an unavoidable collision.

        :raises ValueError: the model has no safety head.
        """
        if self.safety_head is None:
            raise ValueError("this PGM has no safety head (PGMConfig(safety_head=True) adds one)")
        return self.safety_head(self.encode(obs))

    def encode(self, obs: th.Tensor) -> th.Tensor:
        """
        The self token after the encoder, ``(B, d_model)``: what every head reads.

        :param obs: ``(B, obs_size)``.
        """
        x, padding = self.tokenize(obs)
        # the self token is never padded, so no attention row is fully masked (no NaN)
        mask_bias = th.zeros(padding.shape, dtype=x.dtype, device=x.device).masked_fill(padding, -math.inf)[:, None, None, :]
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            x = block(x, mask_bias, self_only=i == last)
        return self.norm(x[:, 0])  # (B, d): the self token has read the scene

    @th.no_grad()
    def probabilities(self, obs: np.ndarray | th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``p_fine (B, 9)`` and ``p_coarse (B, 3)`` for ``(B, obs_size)`` (or one ``(obs_size,)``) observations."""
        x = th.as_tensor(obs, dtype=th.float32).reshape(-1, self.config.obs_size)
        fine, coarse = self(x)
        return fine.softmax(-1), coarse.softmax(-1)

    @th.no_grad()
    def collision_probability(self, obs: np.ndarray | th.Tensor) -> th.Tensor:
        """``(B, 9)`` safety-head probabilities for ``(B, obs_size)`` observations."""
        x = th.as_tensor(obs, dtype=th.float32).reshape(-1, self.config.obs_size)
        return th.sigmoid(self.safety_logits(x))

    def guidance(
        self, obs: np.ndarray | th.Tensor, tau_fine: float | None = None, tau_coarse: float | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Gated prior ``p~_PGM (B, 9)`` and branch ``(B,)`` (:data:`BRANCH_FINE`, ``_COARSE``, ``_NONE``).

        :param obs: Observations.
        :param tau_fine: Override of ``config.tau_fine``.
        :param tau_coarse: Override of ``config.tau_coarse``.
        """
        p_fine, p_coarse = self.probabilities(obs)
        tf = self.config.tau_fine if tau_fine is None else tau_fine
        tc = self.config.tau_coarse if tau_coarse is None else tau_coarse
        return dual_confidence_gate(p_fine, p_coarse, tf, tc)

    # ------------------------------------------------------------------ persistence

    def save(self, path: str | Path) -> Path:
        """Save config and weights as one file (``torch.save`` of plain types and tensors)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        th.save({"format": PGM_FORMAT, "config": asdict(self.config), "state_dict": self.state_dict()}, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> PolicyGuidanceModel:
        """
        Load a model saved by :meth:`save` (``weights_only``: no code is unpickled). Returned in eval mode.

        :raises FileNotFoundError: no such file.
        :raises ValueError: the file is not a PGM file (another file, a corrupt one), named in the message.
        """
        import pickle

        if not Path(path).is_file():
            raise FileNotFoundError(f"{path}: no such PGM file (guider distill writes one, e.g. results/distill/pgm.pt)")
        try:
            data = th.load(path, map_location="cpu", weights_only=True)
        except (pickle.UnpicklingError, EOFError, KeyError, RuntimeError, ValueError, TypeError) as error:
            # a text file fails as KeyError (its first byte read as a pickle opcode), a truncated one as EOFError...
            raise ValueError(f"{path} is not a PGM file ({PGM_FORMAT}, written by guider distill)") from error
        if not isinstance(data, dict) or data.get("format") != PGM_FORMAT:
            raise ValueError(f"{path} is not a PGM file ({PGM_FORMAT})")
        model = cls(PGMConfig(**data["config"]))
        model.load_state_dict(data["state_dict"])
        return model.eval()


# ---------------------------------------------------------------------- gating (Eq. 3)


def coarse_broadcast(p_coarse: th.Tensor) -> th.Tensor:
    """
    Eq. 3: ``p~(a) = p_coarse(c) / |G(c)|`` for every ``a in G(c)``.

    :param p_coarse: ``(B, 3)`` class probabilities (Right, Straight, Left).
    :return: ``(B, 9)``.
    """
    sizes = th.tensor([len(g) for g in COARSE_GROUPS], dtype=p_coarse.dtype, device=p_coarse.device)  # (3,)
    index = th.as_tensor(FINE_TO_COARSE, device=p_coarse.device)  # (9,)
    return (p_coarse / sizes)[:, index]


def dual_confidence_gate(
    p_fine: th.Tensor | np.ndarray, p_coarse: th.Tensor | np.ndarray, tau_fine: float, tau_coarse: float
) -> tuple[th.Tensor, th.Tensor]:
    """
    The dual-confidence cascade of Fig. 3.

    :param p_fine: ``(B, 9)`` fine probabilities.
    :param p_coarse: ``(B, 3)`` coarse probabilities.
    :param tau_fine: Accept the fine distribution where ``max p_fine >= tau_fine``.
    :param tau_coarse: Else accept the coarse broadcast (Eq. 3) where ``max p_coarse >= tau_coarse``; else zero.
    :return: ``prior (B, 9)`` and ``branch (B,)`` int64.
    """
    pf = th.as_tensor(p_fine, dtype=th.float32)
    pc = th.as_tensor(p_coarse, dtype=th.float32)
    fine_ok = pf.max(dim=-1).values >= tau_fine  # (B,)
    coarse_ok = ~fine_ok & (pc.max(dim=-1).values >= tau_coarse)
    prior = th.where(fine_ok[:, None], pf, th.where(coarse_ok[:, None], coarse_broadcast(pc), th.zeros_like(pf)))
    branch = th.full(fine_ok.shape, BRANCH_NONE, dtype=th.int64)
    branch[coarse_ok] = BRANCH_COARSE
    branch[fine_ok] = BRANCH_FINE
    return prior, branch


# ---------------------------------------------------------------------- training


def pgm_loss(
    model: PolicyGuidanceModel,
    obs: th.Tensor,
    actions: th.Tensor,
    confidences: th.Tensor,
    coarse_confidences: th.Tensor | None = None,
    doomed: th.Tensor | None = None,
) -> th.Tensor:
    """
    The confidence-weighted two-head loss (see the module docstring for the exact weighting), plus the safety head's
    binary cross-entropy where ``doomed`` labels are given.

    :param model: The PGM.
    :param obs: ``(B, obs_size)``.
    :param actions: ``(B,)`` teacher fine actions.
    :param confidences: ``(B,)`` teacher confidences ``c``.
    :param coarse_confidences: ``(B,)`` lateral-class confidences ``c_lat`` (default ``c``).
    :param doomed: ``(B, 9)`` in ``[0, 1]``: per action, whether (or the share of rollouts in which) it leads to an
        unavoidable collision; needs a safety head.
    """
    cfg = model.config
    h = model.encode(obs)  # (B, d)
    fine_logits, coarse_logits = model.fine_head(h), model.coarse_head(h)
    w_f = confidences.clamp(min=cfg.min_weight)  # (B,)
    w_c = (confidences if coarse_confidences is None else coarse_confidences).clamp(min=cfg.min_weight)
    ce_f = F.cross_entropy(fine_logits, actions, reduction="none")  # (B,)
    ce_c = F.cross_entropy(coarse_logits, model.fine_to_coarse[actions], reduction="none")
    loss = (w_f * ce_f + cfg.coarse_weight * w_c * ce_c).sum() / w_f.sum()
    if doomed is not None:
        if model.safety_head is None:
            raise ValueError("doomed labels given to a PGM without a safety head (PGMConfig(safety_head=True))")
        pos_weight = th.full((N_FINE,), cfg.safety_pos_weight, dtype=h.dtype)
        bce = F.binary_cross_entropy_with_logits(model.safety_head(h), doomed, pos_weight=pos_weight)  # mean of (B, 9)
        loss = loss + cfg.safety_weight * bce
    return loss


@dataclass(frozen=True)
class TrainConfig:
    """
    PGM training settings.

    :param epochs: Passes over the training set.
    :param batch_size: Mini-batch size.
    :param lr: AdamW peak learning rate (cosine decay to 5 % of it).
    :param weight_decay: AdamW weight decay.
    :param seed: Seed of initialisation and shuffling.
    """

    epochs: int = 40
    batch_size: int = 256
    lr: float = 3e-3
    weight_decay: float = 1e-4
    seed: int = 0


@dataclass
class TrainResult:
    """What :func:`train_pgm` returns: the model (eval mode) and the per-epoch mean loss."""

    model: PolicyGuidanceModel
    losses: list[float] = field(default_factory=list)


def train_pgm(
    obs: np.ndarray,
    actions: np.ndarray,
    confidences: np.ndarray | None = None,
    coarse_confidences: np.ndarray | None = None,
    config: PGMConfig | None = None,
    train: TrainConfig | None = None,
    progress: bool = False,
    doomed: np.ndarray | None = None,
) -> TrainResult:
    """
    Train a PGM on labelled snapshots.

    :param obs: ``(n, obs_size)`` observations.
    :param actions: ``(n,)`` fine labels.
    :param confidences: ``(n,)`` teacher confidences (default 1).
    :param coarse_confidences: ``(n,)`` lateral-class confidences (default ``confidences``).
    :param config: Model config.
    :param train: Training settings.
    :param progress: Show a tqdm bar over epochs.
    :param doomed: ``(n, 9)`` safety labels (:class:`~sb3_guider.guidance.SimulatorTeacher`); trains the safety
        head, which ``config`` must have.
    """
    train = train if train is not None else TrainConfig()
    if doomed is not None and not (config is not None and config.safety_head):
        raise ValueError("doomed labels need a PGM with a safety head: pass config=PGMConfig(safety_head=True)")
    th.manual_seed(train.seed)
    model = PolicyGuidanceModel(config)
    x = th.as_tensor(obs, dtype=th.float32)
    y = th.as_tensor(actions, dtype=th.int64)
    c = th.ones(len(y)) if confidences is None else th.as_tensor(confidences, dtype=th.float32)
    cc = c if coarse_confidences is None else th.as_tensor(coarse_confidences, dtype=th.float32)
    d = None if doomed is None else th.as_tensor(doomed, dtype=th.float32).reshape(len(y), N_FINE)
    opt = th.optim.AdamW(model.parameters(), lr=train.lr, weight_decay=train.weight_decay)
    steps_per_epoch = max(1, math.ceil(len(y) / train.batch_size))
    total_steps = train.epochs * steps_per_epoch
    sched: Any
    if total_steps >= 20:
        sched = th.optim.lr_scheduler.OneCycleLR(
            opt, max_lr=train.lr, total_steps=total_steps, pct_start=0.1, final_div_factor=20.0
        )
    else:  # OneCycleLR needs a warm-up and a decay phase of at least one step each (it divides by their lengths)
        sched = th.optim.lr_scheduler.ConstantLR(opt, factor=1.0, total_iters=0)
    gen = th.Generator().manual_seed(train.seed)
    result = TrainResult(model)
    epochs: Any = range(train.epochs)
    if progress:
        from tqdm.auto import tqdm

        epochs = tqdm(epochs, desc="PGM", unit="epoch")
    model.train()
    for _ in epochs:
        perm = th.randperm(len(y), generator=gen)
        total = 0.0
        for start in range(0, len(y), train.batch_size):
            idx = perm[start : start + train.batch_size]
            loss = pgm_loss(model, x[idx], y[idx], c[idx], cc[idx], None if d is None else d[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            total += loss.item() * len(idx)
        result.losses.append(total / len(y))
        if progress:
            epochs.set_postfix(loss=f"{result.losses[-1]:.4f}")
    model.eval()
    return result


# ---------------------------------------------------------------------- validation


def _reliability(confidence: np.ndarray, correct: np.ndarray, n_bins: int) -> dict[str, Any]:
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    which = np.clip(np.digitize(confidence, edges[1:-1]), 0, n_bins - 1)
    counts = np.bincount(which, minlength=n_bins)
    acc = np.bincount(which, weights=correct, minlength=n_bins) / np.maximum(counts, 1)
    conf = np.bincount(which, weights=confidence, minlength=n_bins) / np.maximum(counts, 1)
    ece = float(np.sum(counts / max(len(confidence), 1) * np.abs(acc - conf)))
    return {
        "edges": edges.tolist(),
        "counts": counts.tolist(),
        "accuracy": acc.tolist(),
        "confidence": conf.tolist(),
        "ece": ece,
    }


def validate_pgm(
    model: PolicyGuidanceModel,
    obs: np.ndarray,
    actions: np.ndarray,
    tau_fine: float | None = None,
    tau_coarse: float | None = None,
    n_bins: int = 10,
) -> dict[str, Any]:
    """
    Validation report on held-out labels (the paper's PGM validation, plus calibration).

    Coverages are shares of all samples; accuracies are within each branch (fine: argmax fine = label; coarse:
    argmax coarse = the label's lateral class).

    :param model: The PGM.
    :param obs: ``(n, obs_size)`` held-out observations.
    :param actions: ``(n,)`` their teacher labels.
    :param tau_fine: Override of ``config.tau_fine``.
    :param tau_coarse: Override of ``config.tau_coarse``.
    :param n_bins: Bins of the reliability diagrams.
    """
    p_fine, p_coarse = model.probabilities(obs)
    tf = model.config.tau_fine if tau_fine is None else tau_fine
    tc = model.config.tau_coarse if tau_coarse is None else tau_coarse
    _, branch = dual_confidence_gate(p_fine, p_coarse, tf, tc)
    pf, pc, br = p_fine.numpy(), p_coarse.numpy(), branch.numpy()
    y = np.asarray(actions)
    fine_correct = pf.argmax(-1) == y
    coarse_correct = pc.argmax(-1) == FINE_TO_COARSE[y]
    n = max(len(y), 1)

    def _acc(mask: np.ndarray, correct: np.ndarray) -> float:
        return float(correct[mask].mean()) if mask.any() else float("nan")

    fine, coarse = br == BRANCH_FINE, br == BRANCH_COARSE
    return {
        "n": len(y),
        "tau_fine": tf,
        "tau_coarse": tc,
        "fine_coverage": float(fine.sum() / n),
        "fine_accuracy": _acc(fine, fine_correct),
        "coarse_coverage": float(coarse.sum() / n),
        "coarse_accuracy": _acc(coarse, coarse_correct),
        "rejection_rate": float((br == BRANCH_NONE).sum() / n),
        "overall_fine_accuracy": float(fine_correct.mean()) if len(y) else float("nan"),
        "overall_coarse_accuracy": float(coarse_correct.mean()) if len(y) else float("nan"),
        "reliability_fine": _reliability(pf.max(-1), fine_correct.astype(float), n_bins),
        "reliability_coarse": _reliability(pc.max(-1), coarse_correct.astype(float), n_bins),
    }


def _auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U, ties counted half); NaN without both classes."""
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(score, kind="stable")
    ranks = np.empty(len(score))
    sorted_scores = score[order]
    # average ranks over ties
    _, first, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    average = first + (counts - 1) / 2.0 + 1.0
    ranks[order] = np.repeat(average, counts)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def validate_safety(
    model: PolicyGuidanceModel, obs: np.ndarray, doomed: np.ndarray, threshold: float = 0.5, n_bins: int = 10
) -> dict[str, Any]:
    """
    Calibration and ranking of the safety head on held-out labels, over all (state, action) pairs.

    :param model: A PGM with a safety head.
    :param obs: ``(n, obs_size)`` held-out observations.
    :param doomed: ``(n, 9)`` their labels (1 = the action leads to an unavoidable collision).
    :param threshold: Veto threshold at which precision and recall are reported.
    :param n_bins: Bins of the reliability diagram.
    :return: ``brier``, ``auc``, ``positive_rate``, ``precision``/``recall`` at ``threshold``, the share of states
        with at least one flagged action, and the reliability diagram (``reliability_safety``).
    """
    p = model.collision_probability(obs).numpy().reshape(-1)
    y = np.asarray(doomed, dtype=np.float64).reshape(-1) >= 0.5
    flagged = p > threshold
    true_pos = int((flagged & y).sum())
    return {
        "n_states": len(obs),
        "threshold": threshold,
        "positive_rate": float(y.mean()) if y.size else float("nan"),
        "brier": float(np.mean((p - y) ** 2)) if y.size else float("nan"),
        "auc": _auc(p, y),
        "precision": float(true_pos / flagged.sum()) if flagged.any() else float("nan"),
        "recall": float(true_pos / y.sum()) if y.any() else float("nan"),
        "flagged_state_share": float(flagged.reshape(-1, N_FINE).any(axis=1).mean()) if y.size else float("nan"),
        "reliability_safety": _reliability(p, y.astype(float), n_bins),
    }


def plot_reliability(report: dict[str, Any], path: str | Path) -> Path:
    """Draw the fine and coarse reliability diagrams of a :func:`validate_pgm` report to an image file."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("reliability_fine", "fine head"), ("reliability_coarse", "coarse head")]
    if "reliability_safety" in report.get("safety", {}):
        panels.append(("safety", "safety head"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 4))
    for ax, (key, title) in zip(axes, panels, strict=True):
        rel = report["safety"]["reliability_safety"] if key == "safety" else report[key]
        edges = np.asarray(rel["edges"])
        centers = (edges[:-1] + edges[1:]) / 2
        counts = np.asarray(rel["counts"])
        acc = np.where(counts > 0, rel["accuracy"], np.nan)
        ax.bar(centers, acc, width=edges[1] - edges[0], edgecolor="k", alpha=0.7, label="accuracy")
        ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
        ax.set(xlim=(0, 1), ylim=(0, 1), title=f"{title} (ECE {rel['ece']:.3f})",
               xlabel="predicted collision probability" if key == "safety" else "max probability",
               ylabel="observed collision share" if key == "safety" else "accuracy")  # fmt: skip
        ax.legend(loc="upper left")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def time_inference(
    model: PolicyGuidanceModel | NumpyPGM, batch_sizes: tuple[int, ...] = (1, 12), repeats: int = 300
) -> dict[int, float]:
    """
    Median wall time (ms) of one gated guidance call (observations in, prior and branch out) per batch size, on the
    current thread setting (call ``torch.set_num_threads(1)`` first, and pin BLAS to one thread for numpy).

    :param model: The PGM (put in eval mode) or its :class:`NumpyPGM`.
    :param batch_sizes: Batch sizes to time.
    :param repeats: Timed calls per batch size (after 20 warm-up calls).
    """
    if isinstance(model, PolicyGuidanceModel):
        model.eval()
    rng = np.random.default_rng(0)
    out = {}
    for b in batch_sizes:
        obs = rng.normal(size=(b, model.config.obs_size)).astype(np.float32)
        times = []
        with th.inference_mode():
            for i in range(repeats + 20):
                t0 = time.perf_counter()
                model.guidance(obs)
                if i >= 20:
                    times.append(time.perf_counter() - t0)
        out[b] = float(np.median(times) * 1e3)
    return out


# ---------------------------------------------------------------------- numpy inference


class NumpyPGM:
    """
    The same forward pass as :class:`PolicyGuidanceModel` in plain numpy (float32), for per-step guidance on one CPU
    thread: for 11 tokens and a batch of 12, torch's per-operator overhead dominates, numpy's is a few times lower.
    Built from a trained model; results match it to float32 rounding.

    The constant factors are folded into the weights once (the layer norms' affine parts into the linear layer that
    reads them, the attention scale into the queries, GELU's ``sqrt(2/pi)`` into ``fc1`` and its ``1/2`` into
    ``fc2``), and the last block computes the query of the self token only: at a 12-robot batch the d64/2-layer
    encoder's elementwise work, not its products, was most of its time.

    :param model: The trained PGM.
    """

    def __init__(self, model: PolicyGuidanceModel) -> None:
        self.config = model.config
        sd = {k: v.detach().cpu().numpy().astype(np.float64) for k, v in model.state_dict().items()}
        types = model.token_type.cpu().numpy()
        self.token_index = model.token_index.cpu().numpy()  # (T, F)
        self.weight = _f32(sd["type_weight"][types])  # (T, F, d): one product per token, batched over the tokens
        self.bias = _f32(sd["type_bias"][types])  # (T, d)
        self.scale = model.feature_scale.cpu().numpy()
        self.slot_x = model.slot_x.cpu().numpy()
        self.blocks = [_fold_block(sd, f"blocks.{i}.", model.config.n_heads) for i in range(model.config.n_layers)]
        self.norm_w, self.norm_b = _f32(sd["norm.weight"]), _f32(sd["norm.bias"])
        self.fine_w, self.fine_b = _f32(sd["fine_head.weight"].T), _f32(sd["fine_head.bias"])
        self.coarse_w, self.coarse_b = _f32(sd["coarse_head.weight"].T), _f32(sd["coarse_head.bias"])
        self.safety = (
            (
                _f32(sd["safety_head.0.weight"].T * _GELU_C),
                _f32(sd["safety_head.0.bias"] * _GELU_C),
                _f32(sd["safety_head.2.weight"].T * (0.5 / _GELU_C)),
                _f32(sd["safety_head.2.bias"]),
            )
            if model.safety_head is not None
            else None
        )

    @staticmethod
    def _ln(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
        return _normalise(x) * w + b

    @staticmethod
    def _block(x: np.ndarray, bias: np.ndarray, p: dict[str, Any], self_only: bool) -> np.ndarray:
        b, t, d = x.shape
        h = p["heads"]
        hd = d // h
        flat = x.reshape(b * t, d)
        z = _normalise(flat)  # ln1 without its affine part (folded into the products below)
        if self_only:  # only the self token's output is read: its query alone, every token's key and value
            kv = (z @ p["kv.weight"] + p["kv.bias"]).reshape(b, t, 2, h, hd)
            q = (z.reshape(b, t, d)[:, 0] @ p["q.weight"] + p["q.bias"]).reshape(b, h, 1, hd)  # (B, H, 1, hd)
            k, v = kv[:, :, 0].transpose(0, 2, 3, 1), kv[:, :, 1].transpose(0, 2, 1, 3)
            residual = x[:, 0]  # (B, d)
        else:
            qkv = (z @ p["qkv.weight"] + p["qkv.bias"]).reshape(b, t, 3, h, hd)
            q = qkv[:, :, 0].transpose(0, 2, 1, 3)  # (B, H, T, hd)
            k, v = qkv[:, :, 1].transpose(0, 2, 3, 1), qkv[:, :, 2].transpose(0, 2, 1, 3)  # (B, H, hd, T), (B, H, T, hd)
            residual = flat  # (B * T, d)
        att = q @ k  # (B, H, Tq, T), already scaled
        att += bias
        att -= att.max(-1, keepdims=True)
        np.exp(att, out=att)
        att /= np.add.reduce(att, -1, keepdims=True)
        tq = q.shape[2]
        y = (att @ v).transpose(0, 2, 1, 3).reshape(b * tq, d)
        x = residual + y @ p["proj.weight"]
        x += p["proj.bias"]
        x += _gelu_folded(_normalise(x) @ p["fc1.weight"] + p["fc1.bias"]) @ p["fc2.weight"]
        x += p["fc2.bias"]
        return x.reshape(b, tq, d)

    def probabilities(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``p_fine (B, 9)``, ``p_coarse (B, 3)`` for ``(B, obs_size)`` observations."""
        h = self.encode(obs)
        fine, coarse = h @ self.fine_w + self.fine_b, h @ self.coarse_w + self.coarse_b
        fine = np.exp(fine - fine.max(-1, keepdims=True))
        coarse = np.exp(coarse - coarse.max(-1, keepdims=True))
        return fine / fine.sum(-1, keepdims=True), coarse / coarse.sum(-1, keepdims=True)

    def collision_probability(self, obs: np.ndarray) -> np.ndarray:
        """``(B, 9)`` safety-head probabilities (the model must have a safety head)."""
        if self.safety is None:
            raise ValueError("this PGM has no safety head (PGMConfig(safety_head=True) adds one)")
        w1, b1, w2, b2 = self.safety  # GELU's constants folded in, as in the blocks
        logits = _gelu_folded(self.encode(obs) @ w1 + b1) @ w2 + b2
        return 1.0 / (1.0 + np.exp(-logits))

    def encode(self, obs: np.ndarray) -> np.ndarray:
        """The normalised self token after the encoder, ``(B, d_model)``."""
        obs = np.asarray(obs, dtype=np.float32).reshape(-1, self.config.obs_size)
        b = obs.shape[0]
        dist = np.sqrt(obs[:, 0:1] ** 2 + obs[:, 1:2] ** 2)  # (B, 1)
        extra = np.concatenate(
            [np.log1p(dist) / np.float32(math.log1p(50.0)), obs[:, 0:2] / np.maximum(dist, 1e-6), np.zeros_like(dist)], axis=1
        )
        aug = np.concatenate([obs * self.scale, extra], axis=1)  # (B, obs_size + 4)
        feats = aug[:, self.token_index]  # (B, T, F)
        x = (feats.transpose(1, 0, 2) @ self.weight).transpose(1, 0, 2) + self.bias  # (T, B, F) @ (T, F, d) -> (B, T, d)
        pad = (np.abs(obs[:, self.slot_x]) < 1e-3) & (np.abs(obs[:, self.slot_x + 1]) < 1e-3)  # (B, O + R)
        bias = np.zeros((b, 1, 1, x.shape[1]), dtype=np.float32)
        bias[:, 0, 0, 1:][pad] = -np.inf
        last = len(self.blocks) - 1
        for i, p in enumerate(self.blocks):
            x = self._block(x, bias, p, i == last)
        return self._ln(x[:, 0], self.norm_w, self.norm_b)  # (B, d)

    def guidance(
        self, obs: np.ndarray, tau_fine: float | None = None, tau_coarse: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Gated prior ``(B, 9)`` and branch ``(B,)``, as :meth:`PolicyGuidanceModel.guidance`, in numpy."""
        pf, pc = self.probabilities(obs)
        tf = self.config.tau_fine if tau_fine is None else tau_fine
        tc = self.config.tau_coarse if tau_coarse is None else tau_coarse
        fine_ok = pf.max(-1) >= tf
        coarse_ok = ~fine_ok & (pc.max(-1) >= tc)
        broadcast = (pc / np.array([len(g) for g in COARSE_GROUPS], dtype=np.float32))[:, FINE_TO_COARSE]
        prior = np.where(fine_ok[:, None], pf, np.where(coarse_ok[:, None], broadcast, 0.0)).astype(np.float32)
        branch = np.where(fine_ok, BRANCH_FINE, np.where(coarse_ok, BRANCH_COARSE, BRANCH_NONE))
        return prior, branch


_GELU_C = math.sqrt(2.0 / math.pi)  # GELU's tanh form: 0.5 f (1 + tanh(c (f + 0.044715 f^3)))


def _f32(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=np.float32)


def _normalise(x: np.ndarray) -> np.ndarray:
    """Layer norm over the last axis without its affine part (eps 1e-5, as ``nn.LayerNorm``)."""
    xc = x - np.add.reduce(x, -1, keepdims=True) * np.float32(1.0 / x.shape[-1])
    scale = np.add.reduce(xc * xc, -1, keepdims=True)
    scale *= np.float32(1.0 / x.shape[-1])
    scale += np.float32(1e-5)
    np.sqrt(scale, out=scale)
    xc /= scale
    return xc


def _gelu_folded(g: np.ndarray) -> np.ndarray:
    """``2 c gelu(f)`` from ``g = c f``: ``g (1 + tanh(g (1 + 0.044715 g^2 / c^2)))``. The layer that produces ``g``
    carries the factor ``c`` and the layer that reads the result ``1 / (2 c)``."""
    u = g * g
    u *= np.float32(0.044715 / _GELU_C**2)
    u += np.float32(1.0)
    u *= g
    np.tanh(u, out=u)
    u += np.float32(1.0)
    u *= g
    return u


def _fold_block(sd: dict[str, np.ndarray], prefix: str, n_heads: int) -> dict[str, Any]:
    """One encoder block's float32 weights with its constants folded in (see :class:`NumpyPGM`); ``x @ W`` layout."""
    w = {name: sd[prefix + name] for name in _BLOCK_PARAMS}
    d = len(w["ln1.weight"])
    qkv_w = w["ln1.weight"][:, None] * w["qkv.weight"].T  # (d, 3d): LN1's scale on the inputs
    qkv_b = w["ln1.bias"] @ w["qkv.weight"].T + w["qkv.bias"]  # LN1's shift through the product
    qkv_w[:, :d] *= (d // n_heads) ** -0.5  # the attention scale, in the queries
    qkv_b[:d] *= (d // n_heads) ** -0.5
    fc1_w = w["ln2.weight"][:, None] * w["fc1.weight"].T * _GELU_C
    fc1_b = (w["ln2.bias"] @ w["fc1.weight"].T + w["fc1.bias"]) * _GELU_C
    return {
        "heads": n_heads,
        "qkv.weight": _f32(qkv_w),
        "qkv.bias": _f32(qkv_b),
        "q.weight": _f32(qkv_w[:, :d]),
        "q.bias": _f32(qkv_b[:d]),
        "kv.weight": _f32(qkv_w[:, d:]),
        "kv.bias": _f32(qkv_b[d:]),
        "proj.weight": _f32(w["proj.weight"].T),
        "proj.bias": _f32(w["proj.bias"]),
        "fc1.weight": _f32(fc1_w),
        "fc1.bias": _f32(fc1_b),
        "fc2.weight": _f32(w["fc2.weight"].T * (0.5 / _GELU_C)),
        "fc2.bias": _f32(w["fc2.bias"]),
    }


class PGMPolicy:
    """
    The Policy Guidance Model acting alone, an SB3-style policy: every robot takes the argmax of the fine head, with
    no gating and no RL agent. A measure of the distilled knowledge itself (how far its advice carries on the states
    a policy visits), not a method of the paper.

    :param model: The trained PGM, or the path of a file saved by :meth:`PolicyGuidanceModel.save`.
    """

    def __init__(self, model: PolicyGuidanceModel | str | Path) -> None:
        if not isinstance(model, PolicyGuidanceModel):
            model = PolicyGuidanceModel.load(model)
        self.pgm = NumpyPGM(model)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Fine-head argmax of every row, shape ``(batch_size,)``."""
        p_fine, _ = self.pgm.probabilities(observation)  # (batch_size, 9)
        return p_fine.argmax(axis=1), state


_BLOCK_PARAMS = (
    "ln1.weight",
    "ln1.bias",
    "qkv.weight",
    "qkv.bias",
    "proj.weight",
    "proj.bias",
    "ln2.weight",
    "ln2.bias",
    "fc1.weight",
    "fc1.bias",
    "fc2.weight",
    "fc2.bias",
)
