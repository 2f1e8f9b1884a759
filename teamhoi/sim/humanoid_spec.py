"""Figures of the AMP humanoid (spec section 1), shared by the MJCF asset, the motion code
and the task. Pure data: no MuJoCo import, so the motion library can use it alone.

Every figure here is restated from `docs/method.md` section 1 (which in turn takes it
from the TeamHOI reference implementation's humanoid); the asset `assets/humanoid.xml` is
checked against these tables by a test, so the two cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Bodies in the humanoid's order (spec 1). Index 0 is the root (pelvis).
BODY_NAMES: tuple[str, ...] = (
    "pelvis",
    "torso",
    "head",
    "right_upper_arm",
    "right_lower_arm",
    "right_hand",
    "left_upper_arm",
    "left_lower_arm",
    "left_hand",
    "right_thigh",
    "right_shin",
    "right_foot",
    "left_thigh",
    "left_shin",
    "left_foot",
)
NUM_BODIES = len(BODY_NAMES)  # 15

# Parent of each body (-1 for the root); the same tree as poselib's skeleton_tree.
BODY_PARENTS: tuple[int, ...] = (-1, 0, 1, 1, 3, 4, 1, 6, 7, 0, 9, 10, 0, 12, 13)

# Offset of each body's frame from its parent's (m), spec 1 ("left mirrored in y").
BODY_OFFSETS: np.ndarray = np.array(
    [
        [0.0, 0.0, 0.0],  # pelvis (root)
        [0.0, 0.0, 0.236151],  # torso
        [0.0, 0.0, 0.223894],  # head
        [-0.02405, -0.18311, 0.2435],  # right_upper_arm
        [0.0, 0.0, -0.274788],  # right_lower_arm
        [0.0, 0.0, -0.258947],  # right_hand
        [-0.02405, 0.18311, 0.2435],  # left_upper_arm
        [0.0, 0.0, -0.274788],  # left_lower_arm
        [0.0, 0.0, -0.258947],  # left_hand
        [0.0, -0.084887, 0.0],  # right_thigh
        [0.0, 0.0, -0.421546],  # right_shin
        [0.0, 0.0, -0.40987],  # right_foot
        [0.0, 0.084887, 0.0],  # left_thigh
        [0.0, 0.0, -0.421546],  # left_shin
        [0.0, 0.0, -0.40987],  # left_foot
    ],
    dtype=np.float64,
)


@dataclass(frozen=True)
class JointSpec:
    """One anatomical joint: the body it moves, its hinge axes in DoF order, and its figures."""

    name: str
    body: str  # the child body this joint moves
    axes: str  # "xyz" for 3-DoF (three hinges x, y, z in sequence) or "y" for 1-DoF
    range_deg: tuple[tuple[float, float], ...]  # one (low, high) per hinge, degrees
    kp: float  # PD stiffness (N m / rad)
    kd: float  # PD damping (N m s / rad)
    torque_limit: float  # the reference's motor gear (N m)
    armature: float

    @property
    def num_dof(self) -> int:
        return len(self.axes)


# Joints in DoF order (spec 1). Torque limits and armature: spec 1 "Torque limits".
JOINTS: tuple[JointSpec, ...] = (
    JointSpec("abdomen", "torso", "xyz", ((-60, 60), (-60, 90), (-50, 50)), 1000, 100, 200, 0.02),
    JointSpec("neck", "head", "xyz", ((-50, 50), (-40, 60), (-45, 45)), 100, 10, 50, 0.01),
    JointSpec("right_shoulder", "right_upper_arm", "xyz", ((-180, 45), (-180, 60), (-90, 90)), 400, 40, 100, 0.02),
    JointSpec("right_elbow", "right_lower_arm", "y", ((-160, 0),), 300, 30, 70, 0.01),
    JointSpec("left_shoulder", "left_upper_arm", "xyz", ((-45, 180), (-180, 60), (-90, 90)), 400, 40, 100, 0.02),
    JointSpec("left_elbow", "left_lower_arm", "y", ((-160, 0),), 300, 30, 70, 0.01),
    JointSpec("right_hip", "right_thigh", "xyz", ((-60, 15), (-140, 60), (-60, 35)), 500, 50, 200, 0.02),
    JointSpec("right_knee", "right_shin", "y", ((0, 160),), 500, 50, 150, 0.02),
    JointSpec("right_ankle", "right_foot", "xyz", ((-30, 30), (-55, 55), (-40, 40)), 400, 40, 90, 0.01),
    JointSpec("left_hip", "left_thigh", "xyz", ((-15, 60), (-140, 60), (-35, 60)), 500, 50, 200, 0.02),
    JointSpec("left_knee", "left_shin", "y", ((0, 160),), 500, 50, 150, 0.02),
    JointSpec("left_ankle", "left_foot", "xyz", ((-30, 30), (-55, 55), (-40, 40)), 400, 40, 90, 0.01),
)
NUM_JOINTS = len(JOINTS)  # 12
NUM_DOF = sum(j.num_dof for j in JOINTS)  # 28

# Start of each joint's DoFs in the 28-vector, plus the total (spec 1: [0,3,...,28]).
DOF_OFFSETS: tuple[int, ...] = tuple(int(x) for x in np.cumsum([0] + [j.num_dof for j in JOINTS]))
assert DOF_OFFSETS == (0, 3, 6, 9, 10, 13, 14, 17, 18, 21, 24, 25, 28)

# Per-DoF hinge names as used in the MJCF ("abdomen_x", ..., "right_elbow", ...).
DOF_NAMES: tuple[str, ...] = tuple((f"{j.name}_{ax}" if j.num_dof == 3 else j.name) for j in JOINTS for ax in j.axes)

DOF_LOW: np.ndarray = np.deg2rad(np.array([r[0] for j in JOINTS for r in j.range_deg], dtype=np.float64))
DOF_HIGH: np.ndarray = np.deg2rad(np.array([r[1] for j in JOINTS for r in j.range_deg], dtype=np.float64))
DOF_KP: np.ndarray = np.array([j.kp for j in JOINTS for _ in j.axes], dtype=np.float64)
DOF_KD: np.ndarray = np.array([j.kd for j in JOINTS for _ in j.axes], dtype=np.float64)
DOF_TORQUE_LIMIT: np.ndarray = np.array([j.torque_limit for j in JOINTS for _ in j.axes], dtype=np.float64)
DOF_ARMATURE: np.ndarray = np.array([j.armature for j in JOINTS for _ in j.axes], dtype=np.float64)
PASSIVE_DAMPING = 0.1  # spec 1
CONTACT_FRICTION = 1.0  # spec 1: friction 1 on every shape

ROOT_HEIGHT_INIT = 0.89  # spec 1 initial state

# Key bodies of the AMP feature, in feature order (spec 6).
KEY_BODY_NAMES: tuple[str, ...] = ("right_hand", "left_hand", "right_foot", "left_foot")
KEY_BODY_IDS: tuple[int, ...] = tuple(BODY_NAMES.index(b) for b in KEY_BODY_NAMES)

# Hands in the task's order: hand 0 = LEFT, hand 1 = RIGHT (conformance README).
HAND_BODY_IDS: tuple[int, int] = (BODY_NAMES.index("left_hand"), BODY_NAMES.index("right_hand"))
FOOT_BODY_IDS: tuple[int, int] = (BODY_NAMES.index("left_foot"), BODY_NAMES.index("right_foot"))
# Bodies whose contact does not count as a fall (spec 3): feet and hands.
FALL_EXEMPT_BODY_IDS: tuple[int, ...] = tuple(sorted(HAND_BODY_IDS + FOOT_BODY_IDS))
HEAD_BODY_ID = BODY_NAMES.index("head")


def pd_action_scale_offset() -> tuple[np.ndarray, np.ndarray]:
    """(scale, offset) of the map target = offset + scale * a, a in [-1, 1]^28 (spec 1).

    3-DoF joints: offset 0, scale = min(1.2 * max|limit| over the joint's hinges, pi).
    1-DoF joints: offset = mid of range, scale = 0.7 * range width.
    """
    scale = np.zeros(NUM_DOF)
    offset = np.zeros(NUM_DOF)
    for j, start in zip(JOINTS, DOF_OFFSETS[:-1]):
        lo = DOF_LOW[start : start + j.num_dof]
        hi = DOF_HIGH[start : start + j.num_dof]
        if j.num_dof == 3:
            s = min(1.2 * float(np.max(np.abs(np.concatenate([lo, hi])))), np.pi)
            scale[start : start + 3] = s
            offset[start : start + 3] = 0.0
        else:
            scale[start] = 0.7 * (hi[0] - lo[0])
            offset[start] = 0.5 * (hi[0] + lo[0])
    return scale, offset
