"""Running mean / standard-deviation normalisers (spec 4, 6, 8: observation, value and AMP
input normalisation).

Statistics are accumulated in float64 (count, mean, M2-style variance) and merged with the
parallel form of Welford's algorithm (Chan et al.), so that feeding a batch at once or in
pieces gives the same statistics up to rounding, and so long runs do not lose precision in
float32. The normaliser is an `nn.Module` whose statistics are registered buffers: they
travel with `state_dict()` (checkpoints, weight blobs for samplers) and `.to(device)`.

Normalisation itself is done in the input's dtype (float32) after casting the statistics, so
forward passes stay cheap.
"""

from __future__ import annotations

import torch
from torch import nn

from teamhoi.constants import OBS_PARTS
from teamhoi.nn.reducer import Reducer, is_group, moments


def merge_moments(
    count_a: torch.Tensor,
    mean_a: torch.Tensor,
    var_a: torch.Tensor,
    count_b: torch.Tensor,
    mean_b: torch.Tensor,
    var_b: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Combine two sets of (count, mean, population variance) into one (Chan's parallel
    update). Variances are population variances (ddof = 0)."""
    total = count_a + count_b
    delta = mean_b - mean_a
    mean = mean_a + delta * (count_b / total)
    m2 = var_a * count_a + var_b * count_b + delta.square() * (count_a * count_b / total)
    return total, mean, m2 / total


class RunningMeanStd(nn.Module):
    """Running mean and variance of vectors of shape `shape`, over every leading dimension.

    normalize(x) = clamp((x - mean) / sqrt(var + epsilon), -clip, clip)   (clip None: no clamp)
    denormalize(y) = clamp(y, -clip, clip) * sqrt(var + epsilon) + mean
    (rl_games' RunningMeanStd clamps the normalised input of its un-normalisation too, so a
    critic output beyond +-clip maps to the edge of the range the targets were clamped to.)

    Before the first `update` the statistics are mean 0, variance 1 (identity map up to eps).
    """

    def __init__(self, shape: int | tuple[int, ...], epsilon: float = 1e-5, clip: float | None = 5.0):
        super().__init__()
        if isinstance(shape, int):
            shape = (shape,)
        if epsilon <= 0:
            raise ValueError(f"RunningMeanStd.epsilon must be > 0, got {epsilon}")
        if clip is not None and clip <= 0:
            raise ValueError(f"RunningMeanStd.clip must be > 0 or None, got {clip}")
        self.shape = tuple(int(s) for s in shape)
        self.epsilon = float(epsilon)
        self.clip = None if clip is None else float(clip)
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(self.shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(self.shape, dtype=torch.float64))

    def extra_repr(self) -> str:
        return f"shape={self.shape}, epsilon={self.epsilon}, clip={self.clip}"

    @torch.no_grad()
    def update(self, x: torch.Tensor, valid: torch.Tensor | None = None, reducer: Reducer | None = None) -> None:
        """Fold the vectors of `x` (..., *shape) into the statistics. `valid` (x's leading
        shape, bool) selects the rows that count (e.g. real teammate tokens, not padding).
        `reducer` (a learner group, `teamhoi.nn.reducer`): fold the rows of every replica's
        `x` instead, so all replicas keep the same statistics."""
        nd = len(self.shape)
        if tuple(x.shape[x.dim() - nd :]) != self.shape:
            raise ValueError(f"RunningMeanStd.update: expected trailing shape {self.shape}, got {tuple(x.shape)}")
        flat = x.detach().reshape(-1, *self.shape).to(device=self.mean.device, dtype=torch.float64)
        if valid is not None:
            flat = flat[valid.reshape(-1).to(flat.device)]
        if is_group(reducer):
            batch_count, batch_mean, batch_var = moments(reducer, flat)
            if float(batch_count) == 0.0:
                return
        else:
            n = flat.shape[0]
            if n == 0:
                return
            batch_mean = flat.mean(dim=0)
            batch_var = flat.var(dim=0, unbiased=False)
            batch_count = torch.tensor(float(n), dtype=torch.float64, device=flat.device)
        if float(self.count) == 0.0:
            self.count.copy_(batch_count)
            self.mean.copy_(batch_mean)
            self.var.copy_(batch_var)
            return
        count, mean, var = merge_moments(self.count, self.mean, self.var, batch_count, batch_mean, batch_var)
        self.count.copy_(count)
        self.mean.copy_(mean)
        self.var.copy_(var)

    def std(self) -> torch.Tensor:
        return torch.sqrt(self.var + self.epsilon)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        mean = self.mean.to(x.dtype)
        std = self.std().to(x.dtype)
        y = (x - mean) / std
        if self.clip is not None:
            y = y.clamp(-self.clip, self.clip)
        return y

    def denormalize(self, y: torch.Tensor) -> torch.Tensor:
        if self.clip is not None:
            y = y.clamp(-self.clip, self.clip)
        return y * self.std().to(y.dtype) + self.mean.to(y.dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # pragma: no cover - alias
        return self.normalize(x)


class ObservationNormalizer(nn.Module):
    """One running normaliser per observation part (spec 4: the reference normalises only
    the proprioception, so `parts=("proprio",)` is the default; any subset of
    `OBS_PARTS` may be chosen). Parts not listed pass through unchanged.

    Teammate tokens share one normaliser over their 9 values; padded slots are excluded from
    the statistics (via the mask) and are set back to exactly zero after normalisation so
    that "zero padding" means zero inputs whatever the statistics (spec 7)."""

    def __init__(
        self,
        proprio_dim: int,
        object_dim: int = 201,
        goal_dim: int = 3,
        teammate_dim: int = 9,
        parts: tuple[str, ...] = ("proprio",),
        clip: float | None = 5.0,
        epsilon: float = 1e-5,
    ):
        super().__init__()
        bad = [p for p in parts if p not in OBS_PARTS]
        if bad:
            raise ValueError(f"ObservationNormalizer.parts: unknown part(s) {bad}; allowed {list(OBS_PARTS)}")
        self.parts = tuple(parts)
        dims = {"proprio": proprio_dim, "object": object_dim, "goal": goal_dim, "teammates": teammate_dim}
        self.norms = nn.ModuleDict({p: RunningMeanStd(dims[p], epsilon=epsilon, clip=clip) for p in self.parts})

    @torch.no_grad()
    def update(self, proprio, object, goal, teammates, teammate_mask, reducer: Reducer | None = None) -> None:
        """`reducer`: fold every replica's observations of a learner group (RunningMeanStd.update)."""
        values = {"proprio": proprio, "object": object, "goal": goal, "teammates": teammates}
        for p, norm in self.norms.items():
            if p == "teammates":
                # A group reduces even a replica whose shard has no teammate slots (n = 1
                # only): every replica must take part in every reduction.
                if teammates.shape[-2] > 0 or is_group(reducer):
                    norm.update(teammates, valid=teammate_mask, reducer=reducer)
            else:
                norm.update(values[p], reducer=reducer)

    @torch.no_grad()
    def outlier_scores(self, parts: dict[str, torch.Tensor], floors: dict[str, torch.Tensor]) -> dict[str, float]:
        """How far a set of observations (one chunk) strays from the statistics, per normalised
        part that has statistics: max over elements of RMS(x - mean) / sqrt(var + floor^2).

        `parts`: part -> (..., width) rows (teammate rows: real tokens only); `floors`: part ->
        (width,) scale below which a deviation is not judged (a fraction of the element's
        physical bound, teamhoi.task.observation_bounds), so an element that was constant so
        far (a standing agent's height) does not make the first fall an outlier. An honest
        chunk scores a few units; values placed near the bounds score (bound / std) (the
        learner service drops chunks above a threshold, docs/reliability.md "Poisoning guard")."""
        out: dict[str, float] = {}
        for p, norm in self.norms.items():
            x = parts.get(p)
            if x is None or float(norm.count) == 0.0 or x.numel() == 0:
                continue
            flat = x.detach().reshape(-1, *norm.shape).to(device=norm.mean.device, dtype=torch.float64)
            rms = (flat - norm.mean).square().mean(dim=0).sqrt()
            floor = floors[p].to(device=norm.mean.device, dtype=torch.float64)
            out[p] = float((rms / torch.sqrt(norm.var + floor.square())).max())
        return out

    def normalize(self, proprio, object, goal, teammates, teammate_mask):
        out = {"proprio": proprio, "object": object, "goal": goal, "teammates": teammates}
        for p, norm in self.norms.items():
            y = norm.normalize(out[p])
            if p == "teammates":
                y = y * teammate_mask.unsqueeze(-1).to(y.dtype)
            out[p] = y
        return out["proprio"], out["object"], out["goal"], out["teammates"]
