"""Quality checks of a clip on our humanoid: foot skating, joint limits, ground penetration.

Definitions (used by `teamhoi motions info` and by the built-in set's acceptance):
- Foot geometry: the spec-1 foot box (half sizes 0.0885 x 0.045 x 0.0275 at (0.045, 0,
  -0.0225) in the foot frame); its 8 corners are the candidate contact points.
- Contact ("stance"): a foot is in contact in a frame when its lowest corner is below
  `contact_height` (default 2.5 cm) above the ground plane z = 0.
- Foot skating per step: for each contact segment (consecutive contact frames of one foot,
  one step), the horizontal path length of the CONTACT MATERIAL POINT: between frames t and
  t+1 we follow the corner that is lowest at t (the same point of the foot at t+1). A foot
  rolling over its heel or toe (the pivot stays put) does not count as skating, sliding
  does. A clip passes when every step skates less than `max_skate_per_step` (2 cm).
- Joint limits: hinge values outside the spec-1 ranges by more than `limit_tolerance_deg`.
- Ground penetration: the lowest foot corner must stay above -`max_penetration` (1 cm).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from teamhoi import rotations as R
from teamhoi.motion import skeleton as S
from teamhoi.motion.clip import Clip
from teamhoi.sim import humanoid_spec as H

FOOT_BOX_CENTER = np.array([0.045, 0.0, -0.0225])  # spec 1, foot frame
FOOT_BOX_HALF = np.array([0.0885, 0.045, 0.0275])
FOOT_CORNERS = FOOT_BOX_CENTER + FOOT_BOX_HALF * np.array(
    [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64
)  # (8, 3)
FOOT_SOLE_Z = FOOT_BOX_CENTER[2] - FOOT_BOX_HALF[2]  # -0.05: ankle height of a flat foot


@dataclass(frozen=True)
class QualityThresholds:
    contact_height: float = 0.025  # m above ground: foot counts as in stance
    max_skate_per_step: float = 0.02  # m, issue #3
    max_penetration: float = 0.01  # m below ground
    limit_tolerance_deg: float = 0.5  # slack for float rounding of stored angles
    min_step_frames: int = 2  # shorter contact blips are not steps


@dataclass
class ClipQuality:
    name: str
    frames: int
    fps: float
    duration: float
    speed: float  # mean horizontal root speed, m/s
    displacement: float  # net horizontal root displacement, m
    steps: int  # contact segments of both feet
    max_skate: float  # m, worst step
    mean_skate: float  # m, mean over steps
    min_foot_height: float  # m, lowest foot corner over the clip
    limit_violation_frames: int
    max_limit_violation_deg: float
    worst_dof: str
    thresholds: QualityThresholds = field(default_factory=QualityThresholds)

    @property
    def skating_ok(self) -> bool:
        return self.max_skate < self.thresholds.max_skate_per_step

    @property
    def limits_ok(self) -> bool:
        return self.limit_violation_frames == 0

    @property
    def ground_ok(self) -> bool:
        return self.min_foot_height >= -self.thresholds.max_penetration

    @property
    def ok(self) -> bool:
        return self.skating_ok and self.limits_ok and self.ground_ok

    def failures(self) -> list[str]:
        out = []
        if not self.skating_ok:
            out.append(
                f"foot skating {100 * self.max_skate:.1f} cm/step >= {100 * self.thresholds.max_skate_per_step:.0f} cm"
            )
        if not self.limits_ok:
            out.append(
                f"joint limits violated in {self.limit_violation_frames} frames (worst {self.worst_dof} by {self.max_limit_violation_deg:.1f} deg)"
            )
        if not self.ground_ok:
            out.append(
                f"ground penetration {100 * -self.min_foot_height:.1f} cm > {100 * self.thresholds.max_penetration:.0f} cm"
            )
        return out


def foot_corners_world(clip: Clip) -> np.ndarray:
    """(T, 2, 8, 3) world positions of the foot-box corners, feet (left, right)."""
    ids = list(H.FOOT_BODY_IDS)
    pos = clip.body_pos[:, ids]  # (T, 2, 3)
    quat = clip.body_quat[:, ids]  # (T, 2, 4)
    return pos[:, :, None, :] + R.quat_rotate(
        quat[:, :, None, :], np.broadcast_to(FOOT_CORNERS, quat.shape[:2] + (8, 3))
    )


def contact_segments(in_contact: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) frame ranges of consecutive True values of a (T,) bool array."""
    padded = np.concatenate(([False], in_contact, [False])).astype(np.int8)
    edges = np.diff(padded)
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)
    return list(zip(starts.tolist(), ends.tolist()))


def step_skating(corners: np.ndarray, th: QualityThresholds) -> list[float]:
    """Per-step skating (m) of one foot from its corners (T, 8, 3)."""
    lowest = np.argmin(corners[:, :, 2], axis=1)  # (T,)
    contact = corners[np.arange(len(corners)), lowest, 2] < th.contact_height
    out = []
    for s, e in contact_segments(contact):
        if e - s < th.min_step_frames:
            continue
        idx = lowest[s : e - 1]
        p0 = corners[np.arange(s, e - 1), idx, :2]
        p1 = corners[np.arange(s + 1, e), idx, :2]
        out.append(float(np.sum(np.linalg.norm(p1 - p0, axis=-1))))
    return out


def evaluate(clip: Clip, thresholds: QualityThresholds | None = None) -> ClipQuality:
    th = thresholds or QualityThresholds()
    corners = foot_corners_world(clip)
    skates = [s for f in range(2) for s in step_skating(corners[:, f], th)]
    xy = clip.root_pos[:, :2]
    path = float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=-1))) if clip.num_frames > 1 else 0.0
    viol = S.dof_limit_violation(clip.dof_pos, tol=np.deg2rad(th.limit_tolerance_deg))
    worst = int(np.argmax(viol.max(axis=0))) if viol.size else 0
    return ClipQuality(
        name=clip.name,
        frames=clip.num_frames,
        fps=clip.fps,
        duration=clip.duration,
        speed=path / clip.duration if clip.duration > 0 else 0.0,
        displacement=float(np.linalg.norm(xy[-1] - xy[0])),
        steps=len(skates),
        max_skate=max(skates) if skates else 0.0,
        mean_skate=float(np.mean(skates)) if skates else 0.0,
        min_foot_height=float(corners[..., 2].min()),
        limit_violation_frames=int(np.sum(np.any(viol > 0, axis=1))),
        max_limit_violation_deg=float(np.rad2deg(viol.max())) if viol.size else 0.0,
        worst_dof=H.DOF_NAMES[worst],
        thresholds=th,
    )
