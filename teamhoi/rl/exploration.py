"""Exploration-noise models of the sampler: the standard-normal eps of a = mean + std * eps.

The actor's Gaussian has a fixed std (spec 7); a noise model only decides how eps is drawn
for one batched forward of every group's agents (rows env-major, then agent, group after
group). Every model keeps each element marginally N(0, 1), so the policy's log-probs, the
PPO ratio and the deterministic evaluation do not depend on which model collected a batch.

- `IndependentNoise`: i.i.d. eps (spec 8), the default;
- `TeamCorrelatedNoise`: eps correlated between the agents of one environment
  (`shaping.team_noise_correlation` > 0; not in the spec), in each agent's heading frame or, for
  the mover, its planar part in the table frame. Why the mover preset uses it:
  docs/results/README.md (mover-formation design choices).

`exploration_noise(cfg.shaping)` picks the model from the run config's `shaping` section.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import torch

from teamhoi.config import TEAM_NOISE_FRAMES, ShapingConfig


class ExplorationNoise(Protocol):
    """Draws eps (B, A) for the flat agent batch `inp` of `groups` [(num_envs, team_size)]."""

    def sample(
        self, inp: Any, groups: list[tuple[int, int]], action_dim: int, generator: torch.Generator
    ) -> torch.Tensor: ...


@dataclass(frozen=True)
class IndependentNoise:
    """i.i.d. standard-normal eps for every agent and action dimension (spec 8)."""

    def sample(
        self, inp: Any, groups: list[tuple[int, int]], action_dim: int, generator: torch.Generator
    ) -> torch.Tensor:
        rows = sum(e * n for e, n in groups)
        return torch.randn((rows, action_dim), generator=generator, dtype=torch.float32)


@dataclass(frozen=True)
class TeamCorrelatedNoise:
    """eps = sqrt(rho) z_team + sqrt(1 - rho) z_agent (see `team_correlated_noise`).

    frame 'table': the team component of action dims 0, 1 (the mover's planar velocity) is drawn
    as radial / tangential about the table centre, read off the object token's first two values
    (the table centre in the agent's heading frame, spec 4). team_sizes: only environments of
    these sizes get the team component; None = all."""

    rho: float
    frame: str = "heading"
    team_sizes: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.rho <= 1.0:
            raise ValueError(f"team_noise_correlation must be in [0, 1], got {self.rho}")
        if self.frame not in TEAM_NOISE_FRAMES:
            raise ValueError(f"team_noise_frame must be one of {list(TEAM_NOISE_FRAMES)}, got {self.frame!r}")

    def sample(
        self, inp: Any, groups: list[tuple[int, int]], action_dim: int, generator: torch.Generator
    ) -> torch.Tensor:
        inward = inp.object[:, :2] if self.frame == "table" else None
        sizes = None if self.team_sizes is None else list(self.team_sizes)
        return team_correlated_noise(groups, action_dim, self.rho, generator, inward=inward, team_sizes=sizes)


def exploration_noise(shaping: ShapingConfig) -> ExplorationNoise:
    """The noise model of a run config's `shaping` section: team-correlated when
    `team_noise_correlation` > 0, else independent (spec 8)."""
    rho = float(shaping.team_noise_correlation)
    if rho <= 0.0:
        return IndependentNoise()
    sizes = shaping.team_noise_team_sizes
    return TeamCorrelatedNoise(rho, shaping.team_noise_frame, None if sizes is None else tuple(sizes))


def team_correlated_noise(
    groups: list[tuple[int, int]],
    action_dim: int,
    rho: float,
    generator: torch.Generator | None = None,
    inward: torch.Tensor | None = None,
    team_sizes: list[int] | None = None,
) -> torch.Tensor:
    """Standard-normal exploration noise (B, A), correlated between the agents of one env.

    groups: (num_envs, team_size) per group, in the sampler's flat row order (env-major, then
    agent). eps = sqrt(rho) z_team + sqrt(1 - rho) z_agent with z_team drawn once per
    environment and action dimension: every element is still marginally N(0, 1), so the
    policy's Gaussian log-probs, the PPO ratio and the deterministic evaluation are unchanged;
    teammates' noises have correlation rho. Actions are in each agent's heading frame, so agents
    that face the table centre get the same "sideways" push and turn round it TOGETHER, the
    one move that raises r_cov for a pair standing opposite (a lone agent's move costs r_ang).
    The likelihood-ratio gradient with marginal log-probs then also credits each agent with
    its teammates' correlated action effects (Stein's lemma: E[eps_i R] = sum_j Sigma_ij
    E[dR/da_j]), a bias toward team-coherent moves of the shared policy; rho = 0 is the plain
    estimator of spec 8.

    inward (B, 2), optional (the mover's "table" frame): each agent's vector to the table
    centre in its heading frame. The team component of action dims 0 and 1 (forward and
    leftward velocity) is then drawn as (radial, tangential) and rotated into each agent's
    heading frame by the unit inward vector c and its +90 degree turn t: (z_r c + z_t t). The
    same z_t moves every agent the same way round the table whether it faces the table, away
    from it or along the rim (the heading frame's "sideways" does that only when all face
    alike). (c, t) is orthonormal, so the marginal stays N(0, I).
    team_sizes: only environments of these team sizes get the team component (the others
    rho = 0); None = all.
    """
    if not 0.0 <= rho <= 1.0:
        raise ValueError(f"team_noise_correlation must be in [0, 1], got {rho}")
    total = sum(e * n for e, n in groups)
    if inward is not None:
        if action_dim < 2 or tuple(inward.shape) != (total, 2):
            raise ValueError(
                f"team_correlated_noise: inward must be ({total}, 2) with action_dim >= 2, "
                f"got {tuple(inward.shape)} and {action_dim}"
            )
    parts, row = [], 0
    for num_envs, team_size in groups:
        team = torch.randn((num_envs, 1, action_dim), generator=generator).expand(num_envs, team_size, action_dim)
        own = torch.randn((num_envs, team_size, action_dim), generator=generator)
        r = rho if team_sizes is None or team_size in team_sizes else 0.0
        if inward is not None:
            c = inward[row : row + num_envs * team_size].reshape(num_envs, team_size, 2).to(team.dtype)
            c = c / torch.linalg.vector_norm(c, dim=-1, keepdim=True).clamp_min(1e-6)
            t = torch.stack([-c[..., 1], c[..., 0]], dim=-1)
            planar = team[..., 0:1] * c + team[..., 1:2] * t
            team = torch.cat([planar, team[..., 2:]], dim=-1)
        parts.append((math.sqrt(r) * team + math.sqrt(1.0 - r) * own).reshape(num_envs * team_size, action_dim))
        row += num_envs * team_size
    return torch.cat(parts, dim=0)
