"""The TeamHOI actor-critic (spec 7) and its CooHOI* variant (spec 11).

- `NetworkConfig` (declared in teamhoi.nn.network_config, the run config's `network`
  section; re-exported here): every architectural figure, validated.
- `PolicyInput`: one flat batch of agent observations, teammates padded to M with a mask.
- `pack_observations(groups)`: many observation groups of different team sizes -> one
  `PolicyInput` (the learner mixes team sizes in a minibatch; samplers batch all groups).
- `TransformerNet`: tokenisers + backbone + head on the action token (one per actor/critic).
- `ActorCritic`: observation normaliser, actor (Gaussian mean, fixed log-std), critic
  (normalised value) and the value normaliser. It is both the learner's model and the
  policy a sampler runs: `inference_state_dict()` is all a sampler needs (no optimiser).

Observations enter raw; the model normalises them with its running statistics (the learner
updates those), so samplers and learner apply exactly the same transform for a version.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch
from torch import nn

from teamhoi.nn.backbone import TeamBackbone
from teamhoi.nn.mirror import ObservationMirror
from teamhoi.nn.network_config import MIRROR_BODY, NetworkConfig  # noqa: F401  (re-exported: the network's API)
from teamhoi.nn.normalizers import ObservationNormalizer, RunningMeanStd
from teamhoi.nn.tokenizers import GOAL_DIM, OBJECT_DIM, TEAMMATE_DIM, Tokenizers, mlp

# ---------------------------------------------------------------------------------------
# Batches of agent observations


@dataclass
class PolicyInput:
    """A flat batch of B agent observations (raw, un-normalised).

    teammates (B, M, 9) with teammate_mask (B, M) bool (True = a real teammate); padded
    slots are zeros. M may be 0 (only single agents, or CooHOI*)."""

    proprio: torch.Tensor  # (B, P)
    object: torch.Tensor  # (B, 201)
    goal: torch.Tensor  # (B, 3)
    teammates: torch.Tensor  # (B, M, 9)
    teammate_mask: torch.Tensor  # (B, M) bool

    @property
    def batch_size(self) -> int:
        return int(self.proprio.shape[0])

    def to(self, device: torch.device | str) -> PolicyInput:
        return PolicyInput(*(getattr(self, f.name).to(device) for f in fields(self)))

    def index(self, idx: torch.Tensor) -> PolicyInput:
        return PolicyInput(*(getattr(self, f.name)[idx] for f in fields(self)))

    def pad_teammates(self, m: int) -> PolicyInput:
        """Zero-pad (never truncate) the teammate axis to m slots."""
        M = self.teammates.shape[1]
        if m < M:
            raise ValueError(f"PolicyInput.pad_teammates: have {M} teammate slots, asked for {m}")
        if m == M:
            return self
        B = self.batch_size
        tm = torch.cat([self.teammates, self.teammates.new_zeros(B, m - M, self.teammates.shape[2])], dim=1)
        mask = torch.cat([self.teammate_mask, self.teammate_mask.new_zeros(B, m - M)], dim=1)
        return PolicyInput(self.proprio, self.object, self.goal, tm, mask)


def flatten_agent_obs(
    proprio: np.ndarray | torch.Tensor,
    object: np.ndarray | torch.Tensor,
    goal: np.ndarray | torch.Tensor,
    teammates: np.ndarray | torch.Tensor,
    pad_to: int | None = None,
    device: torch.device | str = "cpu",
) -> PolicyInput:
    """Arrays with any equal leading shape L (e.g. (E, n) or (T, E, n)) -> PolicyInput of
    prod(L) agents. teammates has shape (*L, n-1, 9); pad_to zero-pads the teammate axis."""

    def t(x):
        return torch.as_tensor(np.asarray(x) if not torch.is_tensor(x) else x, dtype=torch.float32, device=device)

    proprio, object, goal, teammates = t(proprio), t(object), t(goal), t(teammates)
    lead = proprio.shape[:-1]
    if object.shape[:-1] != lead or goal.shape[:-1] != lead or teammates.shape[:-2] != lead:
        raise ValueError(
            "flatten_agent_obs: leading shapes differ: proprio "
            f"{tuple(proprio.shape)}, object {tuple(object.shape)}, goal {tuple(goal.shape)}, "
            f"teammates {tuple(teammates.shape)} (expected (*L, n-1, 9))"
        )
    B = int(np.prod(lead)) if len(lead) else 1
    M = teammates.shape[-2]
    inp = PolicyInput(
        proprio.reshape(B, -1),
        object.reshape(B, -1),
        goal.reshape(B, -1),
        teammates.reshape(B, M, teammates.shape[-1]),
        torch.ones(B, M, dtype=torch.bool, device=device),
    )
    return inp if pad_to is None else inp.pad_teammates(pad_to)


def concat_inputs(inputs: Sequence[PolicyInput], pad_to: int | None = None) -> PolicyInput:
    """Concatenate batches, zero-padding teammates to max(M) (or pad_to when given)."""
    if not inputs:
        raise ValueError("concat_inputs: empty list")
    m = max(x.teammates.shape[1] for x in inputs)
    if pad_to is not None:
        if pad_to < m:
            raise ValueError(f"concat_inputs: pad_to={pad_to} < largest teammate count {m}")
        m = pad_to
    padded = [x.pad_teammates(m) for x in inputs]
    return PolicyInput(*(torch.cat([getattr(x, f.name) for x in padded], dim=0) for f in fields(PolicyInput)))


def pack_observations(
    groups: Sequence[Any], pad_to: int | None = None, device: torch.device | str = "cpu"
) -> PolicyInput:
    """Observation groups of different team sizes -> one padded PolicyInput.

    Each group is anything with attributes `proprio, object, goal, teammates` (e.g. the
    environment's `AgentObs`, shapes (E, n, ...) with teammates (E, n, n-1, 9)) or a dict
    with those keys. Agents are ordered group by group, then in each group's C order."""
    flat = []
    for g in groups:
        get = g.__getitem__ if isinstance(g, dict) else lambda k, g=g: getattr(g, k)
        flat.append(flatten_agent_obs(get("proprio"), get("object"), get("goal"), get("teammates"), device=device))
    return concat_inputs(flat, pad_to=pad_to)


# ---------------------------------------------------------------------------------------
# Networks


class TransformerNet(nn.Module):
    """Tokenisers + backbone + head on the action token (spec 7). out_dim = A (actor mean)
    or 1 (critic)."""

    def __init__(self, cfg: NetworkConfig, out_dim: int, critic: bool = False):
        """`critic`: the critic's network; with `init` 'reference' its action token starts at
        zero (the reference initialises the actor's weight token twice and the critic's never,
        teamhoi_transformer.py `_build_Transformer_critic`)."""
        super().__init__()
        cfg.require_dims()
        reference = cfg.init == "reference"
        self.tokenizers = Tokenizers(
            cfg.proprio_dim,
            OBJECT_DIM,
            GOAL_DIM,
            TEAMMATE_DIM,
            cfg.token_dim,
            cfg.tokenizer_hidden,
            use_teammates=cfg.uses_teammates,
            final_relu=cfg.tokenizer_final_relu,
            zero_biases=reference,
        )
        self.backbone = TeamBackbone(
            cfg.layer_kinds, cfg.token_dim, cfg.heads, cfg.ffn_dim, cfg.teammate_padding, torch_mha_init=reference
        )
        self.head = mlp(cfg.token_dim, cfg.head_hidden, out_dim)
        if reference:
            # The reference's Composer: "default" weight init (torch's), every bias 0.
            for m in self.head.modules():
                if isinstance(m, nn.Linear):
                    nn.init.zeros_(m.bias)
            if critic:
                with torch.no_grad():
                    self.tokenizers.action_token.zero_()
        self.mask_padding = cfg.teammate_padding == "mask"

    def forward(self, proprio, object, goal, teammates, teammate_mask, goal_multiplier: float) -> torch.Tensor:
        return self.head(self.action_token(proprio, object, goal, teammates, teammate_mask, goal_multiplier))

    def action_token(self, proprio, object, goal, teammates, teammate_mask, goal_multiplier: float) -> torch.Tensor:
        """The backbone's output at the action token (index 0), (B, D): what the head reads."""
        # "mask" mode: padded teammate slots are never attended, so they are not encoded either.
        agent, tm = self.tokenizers(
            proprio, object, goal, teammates, goal_multiplier, teammate_mask if self.mask_padding else None
        )
        return self.backbone(agent, tm, teammate_mask, first_token_only=True)[:, 0]


@dataclass
class ActOutput:
    actions: torch.Tensor  # (B, A) sampled (un-clipped) actions
    log_probs: torch.Tensor  # (B,)
    values: torch.Tensor  # (B,) de-normalised values (reward units)
    mean: torch.Tensor  # (B, A)


def gaussian_log_prob(actions: torch.Tensor, mean: torch.Tensor, log_std: float) -> torch.Tensor:
    """Sum over action dims of log N(a; mean, exp(log_std)^2) (diagonal, fixed std)."""
    std = math.exp(log_std)
    z = (actions - mean) / std
    A = actions.shape[-1]
    return -0.5 * z.square().sum(-1) - A * (log_std + 0.5 * math.log(2 * math.pi))


class ActorCritic(nn.Module):
    """Observation normaliser + separate actor and critic transformers + value normaliser.

    The actor's Gaussian has a fixed log-std (spec 7: -2.9), so it has no learnable std.
    The critic predicts normalised values; `value_normalizer` (running mean/std of returns,
    spec 8) maps them to reward units. `goal_multiplier` is a run-time setting of the stage
    (not saved in the state dict)."""

    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        cfg.require_dims()
        self.cfg = cfg
        self.goal_multiplier = float(cfg.goal_multiplier)
        self.obs_normalizer = ObservationNormalizer(cfg.proprio_dim, parts=cfg.obs_norm_parts, clip=cfg.obs_norm_clip)
        self.actor = TransformerNet(cfg, cfg.action_dim)
        self.critic = TransformerNet(cfg, 1, critic=True)
        # clip None: values are not clamped when (de)normalised.
        self.value_normalizer = RunningMeanStd((), clip=cfg.value_norm_clip) if cfg.value_norm else None
        self.mirror = ObservationMirror(MIRROR_BODY, cfg.proprio_dim, cfg.action_dim) if cfg.mirror_symmetry else None
        # The Gaussian's log-std (spec 7: fixed at cfg.log_std). A buffer, not a parameter: no
        # gradient, but it travels with the weights to samplers and into checkpoints, so a
        # scheduled std (PPOConfig.log_std_final) reaches every process with its version.
        self.register_buffer("action_log_std", torch.tensor(float(cfg.log_std)))
        # A host copy for the log-prob formula: reading the buffer every minibatch would
        # synchronise with a CUDA device (the learner avoids host syncs per minibatch).
        self._log_std_value = float(self.action_log_std)
        self._register_load_state_dict_pre_hook(self._default_log_std)
        self.register_load_state_dict_post_hook(lambda module, _keys: module._sync_log_std())

    @property
    def log_std(self) -> float:
        return self._log_std_value

    def set_log_std(self, value: float) -> None:
        self.action_log_std.fill_(float(value))
        self._sync_log_std()

    def _sync_log_std(self) -> None:
        self._log_std_value = float(self.action_log_std)

    def _default_log_std(self, state_dict, prefix, *args) -> None:
        """Weights saved before the log-std was a buffer carry none: theirs was cfg.log_std."""
        state_dict.setdefault(prefix + "action_log_std", torch.tensor(float(self.cfg.log_std)))

    # -- inputs -----------------------------------------------------------------------
    def prepare(self, inp: PolicyInput) -> PolicyInput:
        """Check the teammate width against the config and pad for "zero" mode."""
        M = inp.teammates.shape[1]
        if not self.cfg.uses_teammates:
            return inp
        if M > self.cfg.max_teammates:
            raise ValueError(
                f"input has {M} teammates but NetworkConfig.max_team_size={self.cfg.max_team_size} "
                f"allows at most {self.cfg.max_teammates}"
            )
        if self.cfg.teammate_padding == "zero":
            return inp.pad_teammates(self.cfg.max_teammates)
        return inp

    def _normalized(self, inp: PolicyInput):
        inp = self.prepare(inp)
        p, o, g, tm = self.obs_normalizer.normalize(inp.proprio, inp.object, inp.goal, inp.teammates, inp.teammate_mask)
        if not self.cfg.uses_teammates:
            tm = None
        return p, o, g, tm, inp.teammate_mask

    @torch.no_grad()
    def update_obs_normalizer(self, inp: PolicyInput) -> None:
        self.obs_normalizer.update(inp.proprio, inp.object, inp.goal, inp.teammates, inp.teammate_mask)

    # -- heads ------------------------------------------------------------------------
    def _heads(self, inp: PolicyInput, actor: bool, critic: bool) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """(actor mean (B, A) or None, normalised value (B,) or None).

        With mirror symmetry both nets also see the reflected batch (one forward of 2B rows):
        mean = (mu(o) + M_a mu(M_o o)) / 2, value = (V(o) + V(M_o o)) / 2 (`teamhoi.nn.mirror`)."""
        B = inp.batch_size
        x = self._normalized(self._with_mirrored(inp))
        mean = self.actor(*x, self.goal_multiplier) if actor else None
        v = self.critic(*x, self.goal_multiplier).squeeze(-1) if critic else None
        if self.mirror is not None:
            if mean is not None:
                mean = 0.5 * (mean[:B] + self.mirror.actions(mean[B:]))
            if v is not None:
                v = 0.5 * (v[:B] + v[B:])
        return mean, v

    def _with_mirrored(self, inp: PolicyInput) -> PolicyInput:
        """With mirror symmetry: the batch followed by its reflection (2B rows); else inp."""
        if self.mirror is None:
            return inp
        inp = self.prepare(inp)
        mp, mo, mg, mt = self.mirror.observe(inp.proprio, inp.object, inp.goal, inp.teammates)
        return PolicyInput(
            torch.cat([inp.proprio, mp]),
            torch.cat([inp.object, mo]),
            torch.cat([inp.goal, mg]),
            torch.cat([inp.teammates, mt]),
            torch.cat([inp.teammate_mask, inp.teammate_mask]),
        )

    def actor_mean(self, inp: PolicyInput) -> torch.Tensor:
        return self._heads(inp, actor=True, critic=False)[0]

    def value_normalized(self, inp: PolicyInput) -> torch.Tensor:
        return self._heads(inp, actor=False, critic=True)[1]

    def denormalize_value(self, v: torch.Tensor) -> torch.Tensor:
        return v if self.value_normalizer is None else self.value_normalizer.denormalize(v)

    def normalize_value(self, v: torch.Tensor) -> torch.Tensor:
        return v if self.value_normalizer is None else self.value_normalizer.normalize(v)

    def value(self, inp: PolicyInput) -> torch.Tensor:
        """De-normalised value (reward units), as stored in RolloutChunk.values."""
        return self.denormalize_value(self.value_normalized(inp))

    @torch.no_grad()
    def values_by_block(self, inp: PolicyInput, rows: int) -> torch.Tensor:
        """`value` of each block of `rows` consecutive rows of inp as if it were a batch of
        its own (the same bits), in one pass over all rows (a sampler's critic over a
        horizon: `teamhoi.rl.rollout.Sampler._horizon_values`).

        Why it is the same: every layer up to the head's last computes a row from that row
        alone (GEMM rows, row-wise layer norms, attention per agent and head). The last, a
        GEMM with ONE output column, is not: its kernel takes rows in groups, and a row's
        place in the batch changes its rounding, so it runs per block, on a copy of the
        block's rows (a fresh, aligned buffer, as the per-block forward had)."""
        B = inp.batch_size
        if B % rows:
            raise ValueError(f"values_by_block: {B} rows are not whole blocks of {rows}")
        net = self.critic
        proprio, obj, goal, teammates, mask = self._normalized(self._with_mirrored(inp))
        hidden = net.head[:-1](net.action_token(proprio, obj, goal, teammates, mask, self.goal_multiplier))
        out = []
        for start in range(0, B, rows):
            block = hidden[start : start + rows]
            if self.mirror is not None:  # the block and its reflection, as `_heads` batches them
                block = torch.cat([block, hidden[B + start : B + start + rows]])
            v = net.head[-1](block.clone()).squeeze(-1)
            if self.mirror is not None:
                v = 0.5 * (v[:rows] + v[rows:])
            out.append(self.denormalize_value(v))
        return torch.cat(out)

    def evaluate(self, inp: PolicyInput, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log_probs (B,), normalised values (B,), means (B, A)) with gradients (learner)."""
        mean, v = self._heads(inp, actor=True, critic=True)
        return gaussian_log_prob(actions, mean, self.log_std), v, mean

    @torch.no_grad()
    def act(
        self,
        inp: PolicyInput,
        generator: torch.Generator | None = None,
        deterministic: bool = False,
        noise: torch.Tensor | None = None,
        values: bool = True,
    ) -> ActOutput:
        """Sample actions for samplers: a = mean + exp(log_std) * eps (un-clipped; the env
        clips to [-1, 1]); deterministic=True returns the mean (evaluation). `noise` (B, A):
        the standard-normal eps to use (each element marginally N(0, 1), e.g. correlated
        between teammates); None draws it i.i.d. from `generator`. `values=False` skips the
        critic (ppo.values_from='learner'): the values are zeros, the actions and log-probs
        the same bits (the actor's path and the generator's draws do not depend on it)."""
        mean, v_norm = self._heads(inp, actor=True, critic=values)
        if deterministic:
            actions = mean
        else:
            if noise is not None:
                if noise.shape != mean.shape:
                    raise ValueError(
                        f"noise must have the actions' shape {tuple(mean.shape)}, got {tuple(noise.shape)}"
                    )
                eps = noise.to(device=mean.device, dtype=mean.dtype)
            else:
                eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
            actions = mean + math.exp(self.log_std) * eps
        v = mean.new_zeros(mean.shape[0]) if v_norm is None else self.denormalize_value(v_norm)
        return ActOutput(actions, gaussian_log_prob(actions, mean, self.log_std), v, mean)

    # -- weights for samplers ------------------------------------------------------------
    def inference_state_dict(self) -> dict[str, torch.Tensor]:
        """Everything a sampler needs (networks + normalisers), detached CPU copies."""
        return {k: v.detach().cpu().clone() for k, v in self.state_dict().items()}

    def load_inference_state_dict(self, sd: dict[str, torch.Tensor]) -> None:
        self.load_state_dict(sd, strict=True)
