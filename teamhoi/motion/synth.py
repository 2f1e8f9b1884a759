"""Procedural reference motions on our humanoid: the built-in set (`teamhoi motions synth`).

The paper trains its discriminators on retargeted mocap (spec 6: ACCAD walks, CMU sideways
walks, ACCAD pickups). We cannot ship those, so the built-in set is generated here, with the
same roles: forward walks at several speeds, their time reversal (backward walking), turning,
sideways stepping both ways, standing, and a bend-down-to-lift clip with its reverse.
docs/motions.md explains how to switch to AMASS data instead.

Gait model (all analytic in time, so a clip starts in steady state and is deterministic):
1. Pelvis base trajectory: velocity (forward, sideways) in the heading frame and a yaw rate,
   constant (integrated in closed form) or scaled by a speed profile (integrated
   numerically; the step amplitude follows it, so a clip can start and end standing).
2. Foot plan: each foot alternates swing and stance with period `cycle` and duty factor
   `duty`, the feet half a cycle apart. The foothold of a stance is the pelvis base pose at
   the stance's midpoint offset sideways by `step_width` (so turning and sidestepping place
   feet consistently), with the foot's yaw = the heading at that time.
3. Stance foot: planted; it rolls over its heel edge after heel strike and over its toe edge
   before toe-off (the rolling edge stays fixed: no skating). Swing foot: lifts vertically,
   then moves horizontally with a smoothstep, the sole turning from toe-off to heel-strike
   pitch, and lands vertically.
4. Pelvis height: as high as `pelvis_height` allows with every leg within 99 % of its length
   (the knee keeps ~16 degrees of flexion), smoothed in time; plus sway and yaw oscillation.
5. Legs: analytic two-link IK (thigh 0.4215 m, shin 0.4099 m, spec 1) with the knee axis
   aligned with the foot's lateral axis, then the exact x-y-z hinge decomposition of the
   hip and ankle rotations (teamhoi.rotations.quat_to_hinge_xyz).
6. Upper body: torso lean growing with speed, counter-rotation, arm swing opposite to the
   legs; for the lift clip, two-link arm IK places the hands on a table edge in front.
Every clip is then measured by teamhoi.motion.quality (skating, limits, penetration).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from teamhoi import rotations as R
from teamhoi.motion import ops
from teamhoi.motion.clip import Clip
from teamhoi.motion.formats import npz
from teamhoi.motion.quality import FOOT_BOX_CENTER, FOOT_BOX_HALF, FOOT_SOLE_Z
from teamhoi.sim import humanoid_spec as H

FPS = 60.0
THIGH = float(-H.BODY_OFFSETS[H.BODY_NAMES.index("right_shin"), 2])  # 0.421546
SHIN = float(-H.BODY_OFFSETS[H.BODY_NAMES.index("right_foot"), 2])  # 0.40987
UPPER_ARM = float(-H.BODY_OFFSETS[H.BODY_NAMES.index("right_lower_arm"), 2])
FOREARM = float(-H.BODY_OFFSETS[H.BODY_NAMES.index("right_hand"), 2])
LEG_REACH = 0.99 * (THIGH + SHIN)  # keeps ~16 deg of knee flexion at full reach
ANKLE_HEIGHT = -FOOT_SOLE_Z  # 0.05: ankle above ground with a flat foot
HEEL = np.array([FOOT_BOX_CENTER[0] - FOOT_BOX_HALF[0], 0.0, FOOT_SOLE_Z])  # heel edge, foot frame
TOE = np.array([FOOT_BOX_CENTER[0] + FOOT_BOX_HALF[0], 0.0, FOOT_SOLE_Z])  # toe edge
SIDES = ("right", "left")  # side 0 = right (y < 0), side 1 = left
SIDE_SIGN = np.array([-1.0, 1.0])

_DOF = {n: i for i, n in enumerate(H.DOF_NAMES)}
_BODY = {n: i for i, n in enumerate(H.BODY_NAMES)}


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass(frozen=True)
class GaitParams:
    """Figures of one procedural locomotion clip (speeds in the heading frame)."""

    name: str
    speed_forward: float = 0.0  # m/s
    speed_side: float = 0.0  # m/s, + = left
    yaw_rate: float = 0.0  # rad/s, + = counter-clockwise (left turn)
    cycle: float = 1.0  # s, one stride (two steps)
    duty: float = 0.6  # stance fraction of each foot
    step_width: float = 0.10  # m, lateral foot offset from the pelvis centre line
    clearance: float = 0.07  # m, swing apex of the ankle above a straight path
    pelvis_height: float = 0.87  # m, upper bound; lowered where the legs cannot reach
    sway: float = 0.02  # m, lateral pelvis sway towards the stance foot
    pelvis_yaw_osc: float = 0.06  # rad, pelvis rotation with the steps
    toe_off_pitch: float = 0.35  # rad, heel-up angle at toe-off
    heel_strike_pitch: float = 0.15  # rad, toe-up angle at heel strike
    lean: float = 0.06  # rad, forward torso lean (abdomen y)
    arm_swing: float = 0.3  # rad, shoulder flexion amplitude
    duration: float = 4.0  # s
    stepping: bool = True  # False: feet stay planted (standing)
    # Optional speed profile: (time s, fraction of the speeds and yaw rate) keys, smoothstep
    # between them. Step amplitude (clearance, foot pitches, sway, arm swing) follows the
    # fraction, so at 0 the feet stay planted: starting from and stopping to a stand.
    speed_keys: tuple[tuple[float, float], ...] = ()


@dataclass
class _Pose:
    """Per-frame kinematic targets of one clip (T frames)."""

    pelvis_pos: np.ndarray  # (T, 3)
    pelvis_quat: np.ndarray  # (T, 4)
    ankle_pos: np.ndarray  # (T, 2, 3) right, left
    foot_quat: np.ndarray  # (T, 2, 4)


# ---- pelvis and foot plan -----------------------------------------------------------------


def _speed_fraction(p: GaitParams, t: np.ndarray) -> np.ndarray:
    """The speed profile's fraction at times t (1 everywhere without keys)."""
    t = np.asarray(t, dtype=np.float64)
    if not p.speed_keys:
        return np.ones_like(t)
    times = [k[0] for k in p.speed_keys]
    values = [k[1] for k in p.speed_keys]
    return _keyframes(t, times, values)


def activity(p: GaitParams, t: np.ndarray) -> np.ndarray:
    """Step amplitude in [0, 1]: 0 when standing, full from 30 % of the speed up."""
    if not p.stepping:
        return np.zeros_like(np.asarray(t, dtype=np.float64))
    return smoothstep(_speed_fraction(p, t) / 0.3) if p.speed_keys else np.ones_like(np.asarray(t, dtype=np.float64))


_PROFILE_DT = 1e-3


def _integrated_base_pose(p: GaitParams, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pelvis base pose under a speed profile: yaw and position integrated numerically on a
    1 ms grid from t = 0 (trapezoidal rule), then interpolated."""
    t = np.asarray(t, dtype=np.float64)
    lo = min(0.0, float(t.min()) - 1.0)
    hi = max(p.duration, float(t.max())) + 1.0
    g = np.arange(lo, hi + _PROFILE_DT, _PROFILE_DT)
    f = _speed_fraction(p, g)
    i0 = int(np.argmin(np.abs(g)))

    def integral(rate):
        c = np.concatenate(([0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * _PROFILE_DT)))
        return c - c[i0]

    yaw = integral(p.yaw_rate * f)
    vx = f * (p.speed_forward * np.cos(yaw) - p.speed_side * np.sin(yaw))
    vy = f * (p.speed_forward * np.sin(yaw) + p.speed_side * np.cos(yaw))
    x, y = integral(vx), integral(vy)
    return np.stack((np.interp(t, g, x), np.interp(t, g, y)), axis=-1), np.interp(t, g, yaw)


def _base_pose(p: GaitParams, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pelvis base xy (..., 2) and yaw (...,) at times t (no oscillations): closed form for
    constant speeds, numerical integration under a speed profile."""
    if p.speed_keys:
        return _integrated_base_pose(p, t)
    w = p.yaw_rate
    vx, vy = p.speed_forward, p.speed_side
    yaw = w * t
    if abs(w) < 1e-9:
        x, y = vx * t, vy * t
    else:
        s, c = np.sin(w * t), np.cos(w * t)
        x = (vx * s - vy * (1.0 - c)) / w
        y = (vx * (1.0 - c) + vy * s) / w
    return np.stack((x, y), axis=-1), yaw


def _foothold(p: GaitParams, side: int, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ankle xy (..., 2) and yaw of stance k of a foot (flat-foot ankle position)."""
    offset = 0.5 * side  # the left foot is half a cycle behind the right
    t_mid = (k + 1.0 - 0.5 * p.duty - offset) * p.cycle
    if not p.stepping:
        t_mid = np.zeros_like(np.asarray(t_mid, dtype=np.float64))
    xy, yaw = _base_pose(p, t_mid)
    lateral = SIDE_SIGN[side] * p.step_width
    xy = xy + lateral * np.stack((-np.sin(yaw), np.cos(yaw)), axis=-1)
    return xy, yaw


def _flat_ankle(xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    return np.concatenate((xy, np.full(xy.shape[:-1] + (1,), ANKLE_HEIGHT)), axis=-1)


def _pivot_ankle(
    xy: np.ndarray, yaw: np.ndarray, pitch: np.ndarray, pivot: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Ankle position and foot rotation when the flat foot at (xy, yaw) is pitched about one
    of its sole edges (`pivot`, foot frame), the edge staying where it was."""
    q_yaw = R.quat_about_axis(yaw, 2)
    q = R.quat_mul(q_yaw, R.quat_about_axis(pitch, 1))
    flat = _flat_ankle(xy, yaw)
    edge = flat + R.quat_rotate(q_yaw, np.broadcast_to(pivot, flat.shape))
    return edge - R.quat_rotate(q, np.broadcast_to(pivot, flat.shape)), q


def _stance_mid_time(p: GaitParams, side: int, k: np.ndarray) -> np.ndarray:
    return (k + 1.0 - 0.5 * p.duty - 0.5 * side) * p.cycle


def _stance_foot(p: GaitParams, xy, yaw, u, amp) -> tuple[np.ndarray, np.ndarray]:
    """Foot in stance at progress u in [0, 1]: heel rocker, flat, toe rocker (rocker angles
    scaled by the stance's step amplitude `amp`)."""
    u_heel, u_toe = 0.15, 0.65
    heel_pitch = -amp * p.heel_strike_pitch * np.clip(1.0 - u / u_heel, 0.0, 1.0) ** 2  # ease-out
    toe_pitch = amp * p.toe_off_pitch * np.clip((u - u_toe) / (1.0 - u_toe), 0.0, 1.0) ** 2  # ease-in
    a_heel, q_heel = _pivot_ankle(xy, yaw, heel_pitch, HEEL)
    a_toe, q_toe = _pivot_ankle(xy, yaw, toe_pitch, TOE)
    on_toe = (u > 0.5)[..., None]
    return np.where(on_toe, a_toe, a_heel), np.where(on_toe, q_toe, q_heel)


def _foot_targets(p: GaitParams, side: int, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ankle position (T, 3) and foot rotation (T, 4) of one foot."""
    if not p.stepping:
        xy, yaw = _foothold(p, side, np.zeros_like(t))
        return _flat_ankle(xy, yaw), R.quat_about_axis(yaw, 2)
    offset = 0.5 * side
    phase_total = t / p.cycle + offset
    k = np.floor(phase_total)
    phi = phase_total - k
    swing_frac = 1.0 - p.duty
    in_stance = phi >= swing_frac

    # stance k
    xy_k, yaw_k = _foothold(p, side, k)
    amp_k = activity(p, _stance_mid_time(p, side, k))
    amp_prev = activity(p, _stance_mid_time(p, side, k - 1))
    u = np.clip((phi - swing_frac) / p.duty, 0.0, 1.0)
    a_st, q_st = _stance_foot(p, xy_k, yaw_k, u, amp_k)

    # swing from the end of stance k-1 to the start of stance k
    xy_prev, yaw_prev = _foothold(p, side, k - 1)
    a0, _ = _stance_foot(p, xy_prev, yaw_prev, np.ones_like(t), amp_prev)
    a1, _ = _stance_foot(p, xy_k, yaw_k, np.zeros_like(t), amp_k)
    s = np.clip(phi / swing_frac, 0.0, 1.0)
    sigma = smoothstep((s - 0.1) / 0.75)[..., None]  # horizontal progress after lift-off
    pos = (1.0 - sigma) * a0 + sigma * a1
    # Lift the foot whenever it travels: full clearance from 1 cm of travel, none for a foot
    # that stays put (standing phases of a speed profile), so no swing ever shuffles.
    travel = np.linalg.norm(a1[..., :2] - a0[..., :2], axis=-1)
    lift = smoothstep(travel / 0.01) if p.speed_keys else 1.0
    pos[..., 2] += lift * p.clearance * np.sin(np.pi * s)
    yaw_sw = yaw_prev + R.wrap_angle(yaw_k - yaw_prev) * sigma[..., 0]
    pitch_hold = smoothstep((s - 0.15) / 0.65)
    pitch_sw = amp_prev * p.toe_off_pitch + (-amp_k * p.heel_strike_pitch - amp_prev * p.toe_off_pitch) * pitch_hold
    q_sw = R.quat_mul(R.quat_about_axis(yaw_sw, 2), R.quat_about_axis(pitch_sw, 1))

    ankle = np.where(in_stance[..., None], a_st, pos)
    quat = np.where(in_stance[..., None], q_st, q_sw)
    return ankle, quat


def _gaussian_smooth(x: np.ndarray, sigma_frames: float) -> np.ndarray:
    r = int(np.ceil(3 * sigma_frames))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_frames) ** 2)
    k /= k.sum()
    padded = np.concatenate((np.full(r, x[0]), x, np.full(r, x[-1])))
    return np.convolve(padded, k, mode="valid")


def _hip_offsets() -> np.ndarray:
    return np.stack([H.BODY_OFFSETS[_BODY[f"{s}_thigh"]] for s in SIDES])  # (2, 3)


def gait_pose(p: GaitParams, t: np.ndarray) -> _Pose:
    """Pelvis and foot targets of a locomotion clip at times t (steps 1-4 of the module doc)."""
    xy, yaw = _base_pose(p, t)
    feet = [_foot_targets(p, side, t) for side in (0, 1)]
    ankle = np.stack([f[0] for f in feet], axis=1)
    foot_q = np.stack([f[1] for f in feet], axis=1)

    # Oscillations in the heading frame: sway towards the stance foot and pelvis yaw with the
    # stride (right foot forward <-> pelvis turned left), one period per stride.
    phase = 2.0 * np.pi * t / p.cycle
    amp = activity(p, t)
    sway = amp * p.sway * np.sin(phase + 0.5 * np.pi * (1.0 - p.duty))
    side_dir = np.stack((-np.sin(yaw), np.cos(yaw)), axis=-1)
    xy = xy + sway[..., None] * side_dir
    yaw_osc = amp * p.pelvis_yaw_osc * np.cos(phase)
    q_pelvis = R.quat_about_axis(yaw + yaw_osc, 2)

    # Height: the highest pelvis with both ankles within reach, bounded by pelvis_height.
    hips = (
        xy[:, None, :] + R.quat_rotate(q_pelvis[:, None, :], np.broadcast_to(_hip_offsets(), (len(t), 2, 3)))[..., :2]
    )
    horiz2 = np.sum((ankle[..., :2] - hips) ** 2, axis=-1)
    reach_z = ankle[..., 2] + np.sqrt(np.maximum(LEG_REACH**2 - horiz2, 0.0))
    z_max = np.minimum(p.pelvis_height, reach_z.min(axis=1))
    # Smooth while never exceeding the reachable height (an over-reaching leg would lock
    # its knee and lift the foot off its target): alternate smoothing and clipping.
    z = z_max.copy()
    for _ in range(4):
        z = np.minimum(_gaussian_smooth(z, sigma_frames=0.05 * FPS), z_max)
    z = _gaussian_smooth(z, sigma_frames=0.02 * FPS) - 0.004
    pelvis = np.concatenate((xy, z[:, None]), axis=-1)
    return _Pose(pelvis_pos=pelvis, pelvis_quat=q_pelvis, ankle_pos=ankle, foot_quat=foot_q)


# ---- inverse kinematics ---------------------------------------------------------------------


def two_link_ik(
    root: np.ndarray, target: np.ndarray, l1: float, l2: float, axis_hint: np.ndarray, bend_sign: float
) -> tuple[np.ndarray, np.ndarray]:
    """World rotation of the first link (..., 4) and the hinge angle (...,) of a two-link
    chain whose links hang along -z of their frames and whose middle hinge is about y.

    bend_sign +1 bends like a knee (positive y rotation, lower link swings to -x), -1 like an
    elbow. `axis_hint` (..., 3): desired direction of the hinge (y) axis; it is projected
    perpendicular to the root->target line, so the chain bends in the plane it spans.
    """
    d_vec = target - root
    d = np.linalg.norm(d_vec, axis=-1)
    d_c = np.clip(d, abs(l1 - l2) + 1e-3, 0.999 * (l1 + l2))
    cos_inner = np.clip((l1 * l1 + l2 * l2 - d_c * d_c) / (2 * l1 * l2), -1.0, 1.0)
    theta = bend_sign * (np.pi - np.arccos(cos_inner))
    # chain vector in the first link's frame: (0,0,-l1) + Ry(theta) (0,0,-l2)
    u = np.stack((-l2 * np.sin(theta), np.zeros_like(theta), -(l1 + l2 * np.cos(theta))), axis=-1)
    u_hat = u / np.linalg.norm(u, axis=-1, keepdims=True)
    d_hat = d_vec / np.maximum(d, 1e-9)[..., None]
    y = axis_hint - np.sum(axis_hint * d_hat, axis=-1, keepdims=True) * d_hat
    y = y / np.linalg.norm(y, axis=-1, keepdims=True)
    y_l = np.broadcast_to(np.array([0.0, 1.0, 0.0]), u_hat.shape)
    world = np.stack((d_hat, np.cross(y, d_hat), y), axis=-1)  # columns
    local = np.stack((u_hat, np.cross(y_l, u_hat), y_l), axis=-1)
    rot = world @ np.swapaxes(local, -1, -2)
    return R.matrix_to_quat(rot), theta


def _set_hinges(dof: np.ndarray, joint: str, local_quat: np.ndarray) -> None:
    i = _DOF[f"{joint}_x"]
    dof[:, i : i + 3] = R.quat_to_hinge_xyz(local_quat)


def solve_legs(pose: _Pose, dof: np.ndarray) -> None:
    """Hip (3), knee (1) and ankle (3) hinge values reaching the ankle targets (in place)."""
    T = pose.pelvis_pos.shape[0]
    for side, name in enumerate(SIDES):
        hip = pose.pelvis_pos + R.quat_rotate(
            pose.pelvis_quat, np.broadcast_to(H.BODY_OFFSETS[_BODY[f"{name}_thigh"]], (T, 3))
        )
        hint = R.quat_rotate(pose.foot_quat[:, side], np.broadcast_to([0.0, 1.0, 0.0], (T, 3)))
        hint[:, 2] = 0.0  # knee axis horizontal, along the foot's lateral direction
        q_thigh, knee = two_link_ik(hip, pose.ankle_pos[:, side], THIGH, SHIN, hint, bend_sign=1.0)
        _set_hinges(dof, f"{name}_hip", R.quat_mul(R.quat_conjugate(pose.pelvis_quat), q_thigh))
        dof[:, _DOF[f"{name}_knee"]] = knee
        q_shin = R.quat_mul(q_thigh, R.quat_about_axis(knee, 1))
        _set_hinges(dof, f"{name}_ankle", R.quat_mul(R.quat_conjugate(q_shin), pose.foot_quat[:, side]))


def _torso_frame(pelvis_pos, pelvis_quat, dof) -> tuple[np.ndarray, np.ndarray]:
    q = R.quat_mul(pelvis_quat, R.hinge_xyz_to_quat(dof[:, _DOF["abdomen_x"] : _DOF["abdomen_x"] + 3]))
    pos = pelvis_pos + R.quat_rotate(pelvis_quat, np.broadcast_to(H.BODY_OFFSETS[_BODY["torso"]], pelvis_pos.shape))
    return pos, q


def solve_arms(pelvis_pos, pelvis_quat, dof, hand_targets: np.ndarray) -> None:
    """Shoulder (3) and elbow (1) values putting the hands at world targets (T, 2, 3)."""
    T = pelvis_pos.shape[0]
    torso_pos, torso_q = _torso_frame(pelvis_pos, pelvis_quat, dof)
    for side, name in enumerate(SIDES):
        shoulder = torso_pos + R.quat_rotate(
            torso_q, np.broadcast_to(H.BODY_OFFSETS[_BODY[f"{name}_upper_arm"]], (T, 3))
        )
        # elbow axis: the torso's lateral axis tilted so the elbows point back and out
        hint_local = np.array([0.0, 1.0, 0.0]) + np.array([0.0, 0.0, 0.35 * SIDE_SIGN[side]])
        hint = R.quat_rotate(torso_q, np.broadcast_to(hint_local / np.linalg.norm(hint_local), (T, 3)))
        q_upper, elbow = two_link_ik(shoulder, hand_targets[:, side], UPPER_ARM, FOREARM, hint, bend_sign=-1.0)
        _set_hinges(dof, f"{name}_shoulder", R.quat_mul(R.quat_conjugate(torso_q), q_upper))
        dof[:, _DOF[f"{name}_elbow"]] = elbow


def _upper_body_walk(p: GaitParams, t: np.ndarray, dof: np.ndarray) -> None:
    """Torso lean and counter-rotation, neck keeping the gaze level, arm swing."""
    speed = float(np.hypot(p.speed_forward, p.speed_side)) * _speed_fraction(p, t)
    phase = 2.0 * np.pi * t / p.cycle
    amp = activity(p, t)
    dof[:, _DOF["abdomen_y"]] = p.lean + (0.02 * np.sin(2 * np.pi * t / 3.1) if not p.stepping else 0.0)
    dof[:, _DOF["abdomen_z"]] = -amp * 0.7 * p.pelvis_yaw_osc * np.cos(phase)  # thorax counter-rotates
    dof[:, _DOF["neck_y"]] = -0.6 * p.lean
    dof[:, _DOF["neck_z"]] = -amp * 0.3 * p.pelvis_yaw_osc * np.cos(phase)
    swing = amp * p.arm_swing * np.cos(phase)  # right arm forward when the left leg is
    for side, name in enumerate(SIDES):
        sgn = 1.0 if side == 0 else -1.0
        dof[:, _DOF[f"{name}_shoulder_x"]] = SIDE_SIGN[side] * 0.12  # slight abduction
        dof[:, _DOF[f"{name}_shoulder_y"]] = -sgn * swing  # negative y = flexion (forward)
        fwd = np.maximum(0.0, sgn * swing)
        dof[:, _DOF[f"{name}_elbow"]] = -(0.25 + 0.6 * fwd + 0.1 * speed)


def locomotion_clip(p: GaitParams) -> Clip:
    t = np.arange(int(round(p.duration * FPS)) + 1) / FPS
    pose = gait_pose(p, t)
    dof = np.zeros((len(t), H.NUM_DOF))
    _upper_body_walk(p, t, dof)
    solve_legs(pose, dof)
    return Clip(
        fps=FPS,
        root_pos=pose.pelvis_pos,
        root_quat=pose.pelvis_quat,
        dof_pos=dof,
        name=p.name,
        source=f"synth:{p.name}",
    )


# ---- bend down to lift --------------------------------------------------------------------


@dataclass(frozen=True)
class LiftParams:
    name: str = "lift"
    duration: float = 4.0
    reach_height: float = 0.80  # hands at the table's lower edge (perimeter points z ~0.81)
    lift_height: float = 0.94  # spec 3: held points' target height while carrying
    reach_forward: float = 0.42  # m in front of the pelvis's start
    hand_width: float = 0.22  # m, each hand's lateral offset
    squat_height: float = 0.74  # pelvis height at the reach
    stand_height: float = 0.865
    step_width: float = 0.11


def _keyframes(t: np.ndarray, times: list[float], values: list[float]) -> np.ndarray:
    """Piecewise smoothstep interpolation between key values (held outside)."""
    out = np.full_like(t, values[0], dtype=np.float64)
    for (t0, t1), (v0, v1) in zip(zip(times[:-1], times[1:]), zip(values[:-1], values[1:])):
        w = smoothstep((t - t0) / (t1 - t0))
        out = np.where(t >= t0, v0 + (v1 - v0) * w, out)
    return out


def lift_clip(p: LiftParams = LiftParams()) -> Clip:
    """Stand, bend down so the hands reach a table edge in front, hold, stand up lifting it."""
    t = np.arange(int(round(p.duration * FPS)) + 1) / FPS
    T = len(t)
    keys = [0.0, 0.4, 1.5, 2.0, 3.2, p.duration]
    pelvis = np.zeros((T, 3))
    pelvis[:, 0] = _keyframes(t, keys, [0.0, 0.0, -0.07, -0.07, -0.01, -0.01])
    pelvis[:, 2] = _keyframes(
        t,
        keys,
        [
            p.stand_height,
            p.stand_height,
            p.squat_height,
            p.squat_height,
            p.stand_height - 0.005,
            p.stand_height - 0.005,
        ],
    )
    pelvis_pitch = _keyframes(t, keys, [0.0, 0.0, 0.3, 0.3, 0.05, 0.05])
    q_pelvis = R.quat_about_axis(pelvis_pitch, 1)
    dof = np.zeros((T, H.NUM_DOF))
    dof[:, _DOF["abdomen_y"]] = _keyframes(t, keys, [0.04, 0.04, 0.45, 0.45, 0.12, 0.12])
    dof[:, _DOF["neck_y"]] = _keyframes(t, keys, [0.0, 0.0, -0.35, -0.35, -0.1, -0.1])

    # Hands: hanging beside the thighs, then onto the edge, then lifted to 0.94 m.
    hang = np.zeros((2, 3))
    reach = np.zeros((2, 3))
    lifted = np.zeros((2, 3))
    for side in (0, 1):
        y = SIDE_SIGN[side]
        hang[side] = (-0.01, y * 0.21, p.stand_height - 0.04)  # arm hanging, elbow slightly bent
        reach[side] = (p.reach_forward, y * p.hand_width, p.reach_height)
        lifted[side] = (p.reach_forward - 0.04, y * p.hand_width, p.lift_height)
    w_reach = _keyframes(t, keys, [0.0, 0.0, 1.0, 1.0, 1.0, 1.0])[:, None, None]
    w_lift = _keyframes(t, keys, [0.0, 0.0, 0.0, 0.0, 1.0, 1.0])[:, None, None]
    hands = (1 - w_reach) * hang + w_reach * ((1 - w_lift) * reach + w_lift * lifted)
    solve_arms(pelvis, q_pelvis, dof, hands)

    feet = np.zeros((T, 2, 3))
    for side in (0, 1):
        feet[:, side] = (0.0, SIDE_SIGN[side] * p.step_width, ANKLE_HEIGHT)
    pose = _Pose(pelvis, q_pelvis, feet, R.quat_identity((T, 2)))
    solve_legs(pose, dof)
    return Clip(fps=FPS, root_pos=pelvis, root_quat=q_pelvis, dof_pos=dof, name=p.name, source=f"synth:{p.name}")


# ---- the built-in set ---------------------------------------------------------------------


def _walk(name: str, v: float, cycle: float, **kw) -> GaitParams:
    return GaitParams(name=name, speed_forward=v, cycle=cycle, lean=0.04 + 0.05 * v, arm_swing=0.12 + 0.22 * v, **kw)


FORWARD_WALKS = (
    _walk("walk_forward_0.6", 0.6, 1.30, toe_off_pitch=0.15, heel_strike_pitch=0.08),
    _walk("walk_forward_1.0", 1.0, 1.12, toe_off_pitch=0.3, heel_strike_pitch=0.15, pelvis_height=0.86),
    _walk("walk_forward_1.4", 1.4, 0.95, toe_off_pitch=0.5, heel_strike_pitch=0.25, pelvis_height=0.85),
)
TURN_LEFT = (
    GaitParams(
        name="turn_left_walk",
        speed_forward=0.8,
        yaw_rate=0.6,
        cycle=1.2,
        toe_off_pitch=0.2,
        heel_strike_pitch=0.1,
        lean=0.08,
        arm_swing=0.25,
        duration=5.0,
    ),
    GaitParams(
        name="turn_left_in_place",
        yaw_rate=0.9,
        cycle=1.1,
        duty=0.65,
        step_width=0.11,
        toe_off_pitch=0.0,
        heel_strike_pitch=0.0,
        clearance=0.06,
        lean=0.04,
        arm_swing=0.05,
        sway=0.015,
        pelvis_yaw_osc=0.0,
        duration=4.0,
    ),
)
SIDESTEP_LEFT = GaitParams(
    name="sidestep_left",
    speed_side=0.4,
    cycle=0.8,
    duty=0.62,
    step_width=0.15,
    clearance=0.06,
    toe_off_pitch=0.0,
    heel_strike_pitch=0.0,
    sway=0.0,
    pelvis_yaw_osc=0.0,
    lean=0.05,
    arm_swing=0.0,
    duration=4.0,
)
START_STOP = GaitParams(
    name="walk_start_stop",
    speed_forward=1.0,
    cycle=1.12,
    toe_off_pitch=0.3,
    heel_strike_pitch=0.15,
    pelvis_height=0.86,
    lean=0.08,
    arm_swing=0.3,
    duration=7.0,
    speed_keys=((0.0, 0.0), (1.0, 0.0), (2.6, 1.0), (4.4, 1.0), (6.0, 0.0), (7.0, 0.0)),
)
STAND = GaitParams(
    name="stand", stepping=False, step_width=0.11, lean=0.04, arm_swing=0.0, pelvis_height=0.865, duration=4.0
)


def _stand_clip() -> Clip:
    clip = locomotion_clip(STAND)
    # Quiet standing: slow postural sway of the pelvis (a few mm), feet planted by the IK.
    t = np.arange(clip.num_frames) / clip.fps
    pelvis = clip.root_pos + np.stack(
        (
            0.01 * np.sin(2 * np.pi * t / 3.7),
            0.008 * np.sin(2 * np.pi * t / 4.3 + 1.0),
            0.004 * np.sin(2 * np.pi * t / 2.9),
        ),
        axis=-1,
    )
    pose = _Pose(
        pelvis,
        clip.root_quat,
        np.stack([_foot_targets(STAND, s, t)[0] for s in (0, 1)], 1),
        np.stack([_foot_targets(STAND, s, t)[1] for s in (0, 1)], 1),
    )
    dof = clip.dof_pos.copy()
    solve_legs(pose, dof)
    return clip.with_arrays(root_pos=pelvis, dof_pos=dof)


def builtin_clips() -> dict[str, Clip]:
    """Every clip of the built-in set, by name (deterministic)."""
    clips: dict[str, Clip] = {}
    for p in FORWARD_WALKS:
        c = locomotion_clip(p)
        clips[p.name] = c
        clips[p.name.replace("forward", "backward")] = ops.reverse(c, name=p.name.replace("forward", "backward"))
    for p in TURN_LEFT:
        c = locomotion_clip(p)
        clips[p.name] = c
        right = p.name.replace("left", "right")
        clips[right] = ops.mirror(c, name=right)
    c = locomotion_clip(START_STOP)
    clips[START_STOP.name] = c
    clips["walk_backward_start_stop"] = ops.reverse(c, name="walk_backward_start_stop")
    c = locomotion_clip(SIDESTEP_LEFT)
    clips[SIDESTEP_LEFT.name] = c
    clips["sidestep_right"] = ops.mirror(c, name="sidestep_right")
    clips["stand"] = _stand_clip()
    lift = lift_clip()
    clips["lift"] = lift
    clips["lift_reversed"] = ops.reverse(lift, name="lift_reversed")
    return clips


# Dataset composition (spec 6 / 9). Weights: 1, pickups 2 (spec 6). The start/stop walk
# counts as forward walking (its reversal as backward walking).
FORWARD = [p.name for p in FORWARD_WALKS] + [START_STOP.name]
BACKWARD = [p.name.replace("forward", "backward") for p in FORWARD_WALKS] + ["walk_backward_start_stop"]
TURNS = ["turn_left_walk", "turn_right_walk", "turn_left_in_place", "turn_right_in_place"]
SIDESTEPS = ["sidestep_left", "sidestep_right"]
PICKUPS = ["lift", "lift_reversed"]
DATASETS: dict[str, list[tuple[str, float]]] = {
    # D_full: walking far from the table (forward + sideways walking; spec 9 stage 1). The
    # spec adds backward walking only to D_masked, so both stages share this set.
    "far_table_stage1": [(n, 1.0) for n in FORWARD + TURNS + SIDESTEPS],
    "far_table": [(n, 1.0) for n in FORWARD + TURNS + SIDESTEPS],
    # D_masked: the near-table set: walking + pickup and its reversal (spec 6: "3 ACCAD pickup
    # clips (trimmed; also reversed as lifting)"). The `stand` clip is not in it: neither the
    # spec nor the reference's near_table*.yaml has a standing clip (issue 33).
    "near_table_stage1": [(n, 1.0) for n in FORWARD + TURNS + SIDESTEPS] + [(n, 2.0) for n in PICKUPS],
    # stage 1+2: backward walking joins D_masked.
    "near_table": [(n, 1.0) for n in FORWARD + BACKWARD + TURNS + SIDESTEPS] + [(n, 2.0) for n in PICKUPS],
}
SYNTH_COMMAND = "teamhoi motions synth --out assets/motions"


def write_builtin_set(out_dir: str | Path) -> list[Path]:
    """Generate every clip (`<name>.npz`) and the four dataset YAML files into out_dir."""

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, clip in builtin_clips().items():
        path = out_dir / f"{name}.npz"
        npz.save(clip, path, with_bodies=False)
        written.append(path)
    for set_name, entries in DATASETS.items():
        lines = [
            f"# {set_name}: built-in reference set (spec 6 / 9), generated by `{SYNTH_COMMAND}`",
            "# (teamhoi/motion/synth.py). Same layout as the reference implementation's dataset files.",
            "motions:",
        ]
        for clip_name, weight in entries:
            lines += [f"  - file: {clip_name}.npz", f"    weight: {weight}"]
        path = out_dir / f"{set_name}.yaml"
        path.write_text("\n".join(lines) + "\n")
        written.append(path)
    return written
