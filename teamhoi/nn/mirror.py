"""Left-right mirror symmetry of the carrying task's observations and actions.

Reflect the whole world in a vertical plane through the table centre (world y -> -y about
the centre). The square, rectangular and round tables are symmetric in their own axes, so
the reflected scene is another valid scene of the same task (a table of yaw psi becomes
one of yaw -psi), and every spec-5 reward is unchanged: r_cov is measured along the
table's axes with the min of the two rays per axis, r_ang swaps g+ and g-, the walking
and facing terms use distances and dot products. A policy that is optimal for the task can
therefore be taken mirror-equivariant, pi(M_o o) = M_a pi(o), and its value invariant.

`NetworkConfig.mirror_symmetry` true (the run config's `shaping.mirror_symmetry`; mover body)
builds the actor and critic symmetric by construction (`ActorCritic`): mean(o) =
(mu(o) + M_a mu(M_o o)) / 2 and value(o) = (V(o) + V(M_o o)) / 2. Why (docs/results/README.md): trained pairs kept
turning the same way round the table wherever they stood, and teams of 3-5 drifted 6-19
degrees in the last 2 s, so the final placement was left to chance. The rolled
counter-clockwise perimeter list gives a plain network a handedness; the symmetric one
cannot prefer a direction, must stand still where the scene is symmetric (an edge
midpoint, a corner) unless it has learnt to leave, and every sample teaches the mirrored
situation too (Yu, Turk and Liu 2018, "Learning symmetric and low-energy locomotion",
use the same reflection as a loss; here it is exact).

What each part does under the reflection (layouts in `teamhoi.task.observations`):
- heading-frame vectors (the agent's yaw becomes -yaw): y component negated;
- the 64 perimeter points, rolled so index 0 is nearest and the rest counter-clockwise:
  the reflected list runs clockwise, so slot k takes old slot (64 - k) mod 64, y negated;
- the hand vectors (WORLD axes, left hand first): left and right swap, world y negated;
- teammate blocks: the angle about the table centre and the relative heading (its sin,
  element 4) change sign, the offset's y too;
- the mover's proprioception: lateral velocity and yaw rate change sign, the hands swap
  (heading-frame y negated); its action: leftward velocity and yaw rate change sign.

The humanoid's map (left/right bodies and joints, 28 action dims) is not implemented;
configs reject mirror symmetry for it.

The rectangle's 64 perimeter points are symmetric only to 0.01 m (its edge spacing does
not divide evenly); the square's and the round table's to 1e-15 (checked in tests).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from teamhoi.constants import BODIES, GOAL_DIM, OBJECT_DIM, TEAMMATE_DIM, body_kind
from teamhoi.task.geometry import NUM_PERIMETER_POINTS


def _signed(perm: list[int], sign: list[float]) -> tuple[np.ndarray, np.ndarray]:
    p, s = np.asarray(perm, dtype=np.int64), np.asarray(sign, dtype=np.float32)
    if sorted(p.tolist()) != list(range(len(p))) or s.shape != p.shape:
        raise ValueError("a mirror map must be a permutation with one sign per entry")
    return p, s


def object_mirror(k: int = NUM_PERIMETER_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """(perm, sign) of the object token input: out[..., i] = x[..., perm[i]] * sign[i]."""
    perm, sign = [0, 1, 2], [1.0, -1.0, 1.0]  # table centre, heading frame
    for slot in range(k):
        src = 3 + 3 * ((k - slot) % k)
        perm += [src, src + 1, src + 2]
        sign += [1.0, -1.0, 1.0]
    hands = 3 + 3 * k  # left hand (3), right hand (3), world axes: swap, world y negated
    perm += [hands + 3, hands + 4, hands + 5, hands, hands + 1, hands + 2]
    sign += [1.0, -1.0, 1.0, 1.0, -1.0, 1.0]
    if len(perm) != 3 + 3 * k + 6:
        raise AssertionError("object mirror length")
    return _signed(perm, sign)


GOAL_MIRROR = _signed([0, 1, 2], [1.0, -1.0, 1.0])  # target - centre in the heading frame
# angle | offset x, y | relative heading 6D: R x-axis (cos, sin, 0), R z-axis (0, 0, 1)
TEAMMATE_MIRROR = _signed(list(range(TEAMMATE_DIM)), [-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, 1.0, 1.0, 1.0])


def body_maps(body: str) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """(perm, sign) of the registered body's proprio and of its actions (its BodyKind.mirror);
    ValueError naming the bodies that have one otherwise."""
    mirror = body_kind(body).mirror
    if mirror is None:
        mirrored = [k for k, b in BODIES.items() if b.mirror is not None]
        raise ValueError(f"mirror symmetry: body must be one of {mirrored} (a left/right map), got {body!r}")
    return (
        _signed(list(mirror.proprio_perm), list(mirror.proprio_sign)),
        _signed(list(mirror.action_perm), list(mirror.action_sign)),
    )


class SignedPermutation(nn.Module):
    """x -> x[..., perm] * sign on the last axis (an involution for every map here).
    Non-persistent buffers: they follow .to(device) and stay out of checkpoints."""

    def __init__(self, perm: np.ndarray, sign: np.ndarray):
        super().__init__()
        self.register_buffer("perm", torch.as_tensor(perm, dtype=torch.long), persistent=False)
        self.register_buffer("sign", torch.as_tensor(sign, dtype=torch.float32), persistent=False)

    @property
    def dim(self) -> int:
        return int(self.perm.numel())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.dim:
            raise ValueError(f"mirror map of width {self.dim} applied to a last axis of {x.shape[-1]}")
        return x.index_select(-1, self.perm) * self.sign.to(x.dtype)


class ObservationMirror(nn.Module):
    """The reflection M_o of a `PolicyInput`'s parts and M_a of actions, for one body."""

    def __init__(self, body: str, proprio_dim: int, action_dim: int):
        super().__init__()
        pm, am = body_maps(body)
        if proprio_dim != len(pm[0]) or action_dim != len(am[0]):
            raise ValueError(
                f"mirror symmetry {body!r} needs proprio_dim {len(pm[0])} and action_dim "
                f"{len(am[0])}, got {proprio_dim} and {action_dim}"
            )
        self.proprio = SignedPermutation(*pm)
        self.object = SignedPermutation(*object_mirror())
        self.goal = SignedPermutation(*GOAL_MIRROR)
        self.teammates = SignedPermutation(*TEAMMATE_MIRROR)
        self.actions = SignedPermutation(*am)
        if self.object.dim != OBJECT_DIM or self.goal.dim != GOAL_DIM:
            raise AssertionError("observation layout changed: update teamhoi.nn.mirror")

    def observe(self, proprio, object, goal, teammates):
        """Mirrored raw parts (padded teammate slots are zeros and stay zeros)."""
        return self.proprio(proprio), self.object(object), self.goal(goal), self.teammates(teammates)
