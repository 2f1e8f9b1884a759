"""AMP discriminators (spec 6): D_full and D_masked, each an MLP 625 -> 1024 -> 512 -> 1
(ReLU) with its own running input normaliser.

D_masked sees the masked feature (arm entries zeroed, `teamhoi.motion.amp.mask_arm_features`)
*before* normalisation (spec 6); the masking is applied by the caller
(`teamhoi.rl.amp.StyleRewardModel` / `DiscriminatorLearner`) so this module stays a plain
network. The normaliser of D_masked then sees constant zeros at the masked entries, whose
normalised value is exactly 0 (variance 0, mean 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from teamhoi.motion.amp import mask_arm_features
from teamhoi.nn.normalizers import RunningMeanStd
from teamhoi.nn.tokenizers import mlp

AMP_INPUT_DIM = 625  # spec 6: 5 frames x 125
DISC_HIDDEN: tuple[int, ...] = (1024, 512)


class Discriminator(nn.Module):
    """logit = MLP(normalize(x)). `trunk` holds the hidden layers, `logit` the last linear
    layer (its weights get the logit regularisation of spec 6)."""

    def __init__(
        self,
        input_dim: int = AMP_INPUT_DIM,
        hidden: Sequence[int] = DISC_HIDDEN,
        norm_clip: float | None = 5.0,
        logit_init_scale: float | None = None,
    ):
        super().__init__()
        self.input_dim = int(input_dim)
        self.normalizer = RunningMeanStd(self.input_dim, clip=norm_clip)
        self.trunk = mlp(self.input_dim, tuple(hidden)[:-1], tuple(hidden)[-1], final_activation=True)
        self.logit = nn.Linear(tuple(hidden)[-1], 1)
        if logit_init_scale is not None:
            # The reference's discriminator init (teamhoi_transformer.py _build_disc): trunk
            # weights torch's default ("default" initializer) with biases 0, logit weights
            # U(-s, s) (DISC_LOGIT_INIT_SCALE 1.0), logit bias 0.
            for m in self.trunk.modules():
                if isinstance(m, nn.Linear):
                    nn.init.zeros_(m.bias)
            nn.init.uniform_(self.logit.weight, -float(logit_init_scale), float(logit_init_scale))
            nn.init.zeros_(self.logit.bias)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalizer.normalize(x)

    def logits_from_normalized(self, xn: torch.Tensor) -> torch.Tensor:
        """(N, input_dim) normalised inputs -> (N,) logits (the gradient penalty needs the
        normalised input as the differentiation variable)."""
        return self.logit(self.trunk(xn)).squeeze(-1)

    def logits_by_block(self, x: torch.Tensor, rows: int) -> list[torch.Tensor]:
        """forward(x) of each block of `rows` consecutive rows as if it were a call of its
        own (the same bits): the trunk on all rows at once (row-wise), the logit layer, a
        GEMM with one output column whose rounding depends on a row's place in the batch,
        per block on a fresh copy of its rows (`ActorCritic.values_by_block`)."""
        hidden = self.trunk(self.normalize(x))
        return [self.logit(hidden[s : s + rows].clone()).squeeze(-1) for s in range(0, hidden.shape[0], rows)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw (un-normalised) inputs (N, input_dim) -> logits (N,)."""
        if x.shape[-1] != self.input_dim:
            raise ValueError(f"Discriminator: expected last dim {self.input_dim}, got {tuple(x.shape)}")
        return self.logits_from_normalized(self.normalize(x))

    def weight_tensors(self) -> list[torch.Tensor]:
        """Every Linear weight (not biases): the weight-decay term of spec 6."""
        return [m.weight for m in self.modules() if isinstance(m, nn.Linear)]


# ---------------------------------------------------------------------------------------
# Style reward (spec 6): pure functions of logits and d_np, shared by samplers (reward) and
# the discriminator learner (logging). Re-exported by `teamhoi.rl.amp`.

STYLE_REWARD_SCALE = 2.0  # spec 6
STYLE_PROB_FLOOR = 1e-4  # spec 6: max(1 - D, 1e-4)
BLEND_DISTANCE = 1.0  # spec 6: m from the table where the blend is 1/2
BLEND_SHARPNESS = 15.0  # spec 6
FAR_DISTANCE = 1.0  # spec 6: D_full trains on the agent windows whose 5 frames are all farther (m)


def style_reward_from_logits(logits: torch.Tensor, scale: float = STYLE_REWARD_SCALE) -> torch.Tensor:
    """r = -log(max(1 - sigmoid(logit), 1e-4)) * scale (spec 6)."""
    return -torch.log(torch.clamp_min(1.0 - torch.sigmoid(logits), STYLE_PROB_FLOOR)) * scale


def style_blend(
    np_dist_windows: torch.Tensor, distance: float = BLEND_DISTANCE, sharpness: float = BLEND_SHARPNESS
) -> torch.Tensor:
    """b = mean over the window's frames of sigmoid(15 (1.0 - d_np)): 1 near the table, 0 far.
    np_dist_windows (..., 5) -> (...)."""
    return torch.sigmoid(sharpness * (distance - np_dist_windows)).mean(dim=-1)


def blend_style_rewards(r_full: torch.Tensor, r_masked: torch.Tensor, blend: torch.Tensor) -> torch.Tensor:
    """r_style = (1 - b) r_full + b r_masked (spec 6)."""
    return (1.0 - blend) * r_full + blend * r_masked


def far_from_table(np_dist_windows: torch.Tensor, distance: float = FAR_DISTANCE) -> torch.Tensor:
    """True where every frame of the window is farther than `distance` from the table: the
    agent windows D_full is trained on (spec 6). (..., 5) -> (...) bool."""
    return (np_dist_windows > distance).all(dim=-1)


def masked_input(windows: torch.Tensor) -> torch.Tensor:
    """The D_masked input: arm entries zeroed before normalisation (spec 6)."""

    return mask_arm_features(windows)


@dataclass
class StyleReward:
    r_full: torch.Tensor  # (N,)
    r_masked: torch.Tensor  # (N,)
    blend: torch.Tensor  # (N,)
    r_style: torch.Tensor  # (N,)


class DiscriminatorPair(nn.Module):
    """D_full and D_masked with their normalisers (spec 6). This module is the discriminator
    weight snapshot samplers hold (`style_reward`), and the model `DiscriminatorLearner`
    trains; its `state_dict()` is the blob the discriminator service publishes."""

    def __init__(
        self,
        hidden: Sequence[int] = DISC_HIDDEN,
        style_reward_scale: float = STYLE_REWARD_SCALE,
        input_dim: int = AMP_INPUT_DIM,
        norm_clip: float | None = 5.0,
        logit_init_scale: float | None = None,
    ):
        super().__init__()
        if input_dim != AMP_INPUT_DIM:
            raise ValueError(f"DiscriminatorPair.input_dim must be {AMP_INPUT_DIM} (5 x 125, spec 6), got {input_dim}")
        self.style_reward_scale = float(style_reward_scale)
        self.full = Discriminator(input_dim, hidden, norm_clip, logit_init_scale)
        self.masked = Discriminator(input_dim, hidden, norm_clip, logit_init_scale)

    def logits(self, windows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw agent/demo windows (N, 625) -> (D_full logits, D_masked logits), each (N,)."""
        return self.full(windows), self.masked(masked_input(windows))

    def style_reward_terms(self, windows: torch.Tensor, np_dist_windows: torch.Tensor) -> StyleReward:
        return self.terms_from_logits(*self.logits(windows), np_dist_windows)

    def terms_from_logits(
        self, full_logits: torch.Tensor, masked_logits: torch.Tensor, np_dist_windows: torch.Tensor
    ) -> StyleReward:
        """The spec-6 terms from the two discriminators' logits (N,) and d_np (N, 5)."""
        r_full = style_reward_from_logits(full_logits, self.style_reward_scale)
        r_masked = style_reward_from_logits(masked_logits, self.style_reward_scale)
        b = style_blend(np_dist_windows)
        return StyleReward(r_full, r_masked, b, blend_style_rewards(r_full, r_masked, b))

    @torch.no_grad()
    def style_rewards_by_block(self, windows: torch.Tensor, np_dist_windows: torch.Tensor, rows: int) -> torch.Tensor:
        """`style_reward` of each block of `rows` consecutive rows as if it were a call of its
        own (the same bits), with one trunk pass per discriminator over all rows (a sampler's
        horizon: `teamhoi.rl.rollout.Sampler._horizon_style_rewards`); the reward formula runs
        per block, so its element-wise kernels see the shapes of a per-block call."""
        if windows.shape[0] % rows:
            raise ValueError(f"style_rewards_by_block: {windows.shape[0]} rows are not whole blocks of {rows}")
        full = self.full.logits_by_block(windows, rows)
        masked = self.masked.logits_by_block(masked_input(windows), rows)
        return torch.cat(
            [
                self.terms_from_logits(f, m, np_dist_windows[i * rows : (i + 1) * rows]).r_style
                for i, (f, m) in enumerate(zip(full, masked))
            ]
        )

    @torch.no_grad()
    def style_reward(self, windows: torch.Tensor, np_dist_windows: torch.Tensor) -> torch.Tensor:
        """The blended style reward r_style (N,) for agent windows (N, 625) with d_np (N, 5)."""
        return self.style_reward_terms(windows, np_dist_windows).r_style

    def inference_state_dict(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().cpu().clone() for k, v in self.state_dict().items()}


def build_discriminators(amp_cfg: Any) -> DiscriminatorPair:
    """DiscriminatorPair from a config section with `hidden_sizes` and `style_reward_scale`
    (e.g. `teamhoi.rl.amp_config.AMPConfig`, the run config's `amp` section)."""
    return DiscriminatorPair(hidden=tuple(amp_cfg.hidden_sizes), style_reward_scale=float(amp_cfg.style_reward_scale))
