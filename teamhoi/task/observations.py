"""Observations of the carrying task (spec 4), pure numpy, vectorised over E scenes x n agents.

Every quantity is expressed in the observing agent's heading frame (yaw-only rotation of its
root, root at the origin). Layouts follow the conformance vectors (tests/conformance/) and spec 4:

    proprio (223)  = root height (1) | 14 non-root body positions (42) | 15 body rotations
                     as 6D (90; the root's entry is its GLOBAL rotation) | 15 linear (45) and
                     15 angular (45) velocities
    object (201)   = table centre with z := 1.0 (3) | 64 perimeter points rolled so index 0 is
                     the one nearest the root, counter-clockwise after it (192) | nearest
                     perimeter point -> hand vectors, left hand first (6; WORLD axes, as in
                     the reference and the conformance vectors: see `object_obs`)
    goal (3)       = target - table centre (xy, z = 0; during putdown z = 0.78 - max hand z)
    teammates (9)  = angle about the table centre (1) | relative root xy (2) | relative
                     heading as 6D (6), one block per agent j in index order, the observer's
                     own block included (angle 0, offset 0, identity); `drop_self` removes it.
                     The flat conformance layout puts the observer's block first, then the
                     others in ascending index (`observer_first`).

The conformance `out_task_obs` is object | goal | teammates flattened (204 + 9 n).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from teamhoi import rotations as rot

# GOAL_DIM and OBJECT_DIM are read as observations.GOAL_DIM / .OBJECT_DIM (task/env.py, rl/wire.py):
# explicit re-exports, which the linter does not remove as unused.
from teamhoi.constants import GOAL_DIM as GOAL_DIM
from teamhoi.constants import HUMANOID_PROPRIO_DIM, TEAMMATE_DIM
from teamhoi.constants import OBJECT_DIM as OBJECT_DIM
from teamhoi.sim.state import BodyState
from teamhoi.task import geometry as geo

PROPRIO_DIM = HUMANOID_PROPRIO_DIM  # the humanoid body's; the mover's is its own
OBJECT_CENTRE_HEIGHT = 1.0  # spec 4.2: the table centre's z is replaced by 1.0
PUTDOWN_GOAL_HEIGHT = 0.78  # spec 3 / 4.3: target height during the putdown phase


def _heading_yaw(root_quat: np.ndarray) -> np.ndarray:
    return rot.heading_angle(geo.as_f64(root_quat))


# ---- proprioception (spec 4.1) ------------------------------------------------------------------


def proprio_from_arrays(
    body_pos: np.ndarray, body_quat: np.ndarray, body_vel: np.ndarray, body_ang_vel: np.ndarray
) -> np.ndarray:
    """Self proprioception (E, n, 223) from (E, n, 15, 3 / 4) body arrays (body 0 = root)."""
    pos, quat = geo.as_f64(body_pos), geo.as_f64(body_quat)
    vel, ang = geo.as_f64(body_vel), geo.as_f64(body_ang_vel)
    if pos.ndim != 4 or pos.shape[-2:] != (15, 3):
        raise ValueError(f"body_pos must be (E, n, 15, 3), got {pos.shape}")
    e, n = pos.shape[:2]
    root_pos, root_quat = pos[:, :, 0], quat[:, :, 0]
    yaw = rot.heading_angle(root_quat)[:, :, None]  # (E, n, 1) broadcast over bodies
    local_pos = geo.to_heading_frame(yaw, pos[:, :, 1:] - root_pos[:, :, None])  # (E, n, 14, 3)
    heading_inv = rot.quat_about_axis(-yaw, rot.Z_AXIS)  # (E, n, 1, 4)
    local_rot = rot.quat_to_tan_norm(rot.quat_mul(heading_inv, quat))  # (E, n, 15, 6)
    local_rot[:, :, 0] = rot.quat_to_tan_norm(root_quat)  # the root's entry is global (spec 4.1)
    local_vel = geo.to_heading_frame(yaw, vel)
    local_ang = geo.to_heading_frame(yaw, ang)
    out = np.concatenate(
        [
            root_pos[..., 2:3],
            local_pos.reshape(e, n, 42),
            local_rot.reshape(e, n, 90),
            local_vel.reshape(e, n, 45),
            local_ang.reshape(e, n, 45),
        ],
        axis=-1,
    )
    return out.astype(np.float32)


def proprio(body_state: BodyState) -> np.ndarray:
    """Self proprioception (E, n, 223) of every agent (spec 4.1)."""
    return proprio_from_arrays(
        body_state.body_pos, body_state.body_quat, body_state.body_lin_vel, body_state.body_ang_vel
    )


# ---- task observations (spec 4.2 - 4.4) ---------------------------------------------------------


@dataclass
class TaskObs:
    """Task parts of the observation, float32: object (E, n, 201), goal (E, n, 3) (NOT scaled
    by the goal multiplier), teammates (E, n, n, 9) with the observer's own block."""

    object: np.ndarray
    goal: np.ndarray
    teammates: np.ndarray
    state: ObjectState | None = None  # what `object` and `teammates` were computed from

    def flat(self) -> np.ndarray:
        """The conformance layout (E, n, 204 + 9 n): object | goal | teammate blocks, the
        blocks OBSERVER FIRST (own block, then the other agents in ascending index), as in
        the conformance vectors; `teammates` itself is in plain index order [e, i, j]."""
        e, n = self.object.shape[:2]
        tm = observer_first(self.teammates).reshape(e, n, n * TEAMMATE_DIM)
        return np.concatenate([self.object, self.goal, tm], axis=-1)


@dataclass
class ObjectState:
    """The compact state the object token (spec 4.2) and the teammate cues (spec 4.4) are
    functions of, given the world perimeter of the table: `object_obs_from_state` and
    `teammate_obs_from_state` rebuild them exactly (the environment computes them with the
    same two functions, so a receiver of this state, with the table's pose, gets the same
    bits; teamhoi.rl.wire)."""

    table_pos: np.ndarray  # (E, 3) float64
    root_pos: np.ndarray  # (E, n, 3) float64
    yaw: np.ndarray  # (E, n) float64 heading angle of every root
    roll_start: np.ndarray  # (E, n) int64 perimeter index shown first in the object token
    hand_vectors: np.ndarray  # (E, n, 6) float32: nearest perimeter point -> hand, left first


def object_state(
    table_pos: np.ndarray,
    rim_world: np.ndarray,
    root_pos: np.ndarray,
    root_quat: np.ndarray,
    hand_pos: np.ndarray,
    roll_start: np.ndarray | None = None,
) -> ObjectState:
    """The `ObjectState` of the agents (arguments as in `object_obs`)."""
    table_pos, rim = geo.as_f64(table_pos), geo.as_f64(rim_world)
    root, hands = geo.as_f64(root_pos), geo.as_f64(hand_pos)
    e, n = root.shape[:2]
    # Roll the points so index 0 is the one nearest to the root, then counter-clockwise. The
    # reference (and the conformance vectors) pick it by 3D distance here, unlike the xy
    # nearest point of the rewards (spec 5); the two differ only for near-ties.
    if roll_start is None:
        near, _ = geo.nearest_perimeter_index_3d(root, rim)  # (E, n)
    else:
        near = np.array(roll_start, dtype=np.int64).reshape(e, n)  # a copy: the state outlives the step
    # Hand vectors from each hand's nearest perimeter point (3D distance, as in r_hand).
    # NOTE: these 6 values stay in WORLD axes. Spec 4 says "all in the agent's heading frame",
    # but the reference implementation, and therefore the conformance vectors we must
    # reproduce (`out_task_obs[..., 195:201]`), leave them unrotated; we follow the vectors.
    hidx, _ = geo.nearest_perimeter_index_3d(hands.reshape(e, n * 2, 3), rim)
    hand_vec = hands - geo.gather_points(rim, hidx).reshape(e, n, 2, 3)
    return ObjectState(
        table_pos=table_pos.copy(),
        root_pos=root.copy(),
        yaw=_heading_yaw(root_quat),
        roll_start=near,
        hand_vectors=hand_vec.reshape(e, n, 6).astype(np.float32),
    )


def _turn_into(c: np.ndarray, s: np.ndarray, dx: np.ndarray, dy: np.ndarray, out_x, out_y) -> None:
    """Write (c dx + s dy, c dy - s dx) into `out_x`, `out_y` (float32 views): the float64
    operations of `geometry.to_heading_frame` in its order, so its bits, given the cosine and
    sine of the yaw (computed once for everything an agent's frame turns)."""
    a = c * dx
    b = s * dy
    a += b
    out_x[...] = a
    np.multiply(c, dy, out=a)
    np.multiply(s, dx, out=b)
    a -= b
    out_y[...] = a


def object_obs_from_state(state: ObjectState, rim_world: np.ndarray) -> np.ndarray:
    """Object token input (E, n, 201) float32 of an `ObjectState` and the (E, K, 3) world
    perimeter of the table (spec 4.2).

    The float64 operations of the plain form (`geometry.to_heading_frame` of the rolled
    perimeter minus the root, tests/unit/test_task_observations.py holds it) on the same
    operands, so the same bits, laid out for numpy (issue 36: the learner rebuilds this
    column for every agent-step it receives): each agent's rolled perimeter is one window
    of the perimeter laid out twice, gathered a coordinate plane at a time as contiguous
    (A, K) rows straight from a strided window view (no index array, no modulo), with the
    yaw's cosine and sine computed once for the centre and the points. Fewer and smaller
    temporaries beat fewer numpy calls here: the decode shares the core's caches with
    everything else the service does (spreading the cosine over the rows to make every
    multiply contiguous was 5 % slower in the whole decode, though faster alone)."""
    rim, root, yaw = geo.as_f64(rim_world), geo.as_f64(state.root_pos), geo.as_f64(state.yaw)
    e, n = root.shape[:2]
    k = rim.shape[1]
    agents = e * n
    out = np.empty((e, n, 3 + 3 * k + 6), dtype=np.float32)
    c, s = np.cos(yaw), np.sin(yaw)
    table_pos = geo.as_f64(state.table_pos)
    # the centre with z := 1.0, minus the root, turned
    _turn_into(
        c, s, table_pos[:, None, 0] - root[..., 0], table_pos[:, None, 1] - root[..., 1], out[..., 0], out[..., 1]
    )
    out[..., 2] = OBJECT_CENTRE_HEIGHT - root[..., 2]
    start = np.asarray(state.roll_start, dtype=np.int64).reshape(agents) % k
    doubled = np.empty((3, e, 2 * k))  # C order: each window below is k contiguous values
    doubled[..., :k] = doubled[..., k:] = np.moveaxis(rim, -1, 0)
    windows = np.lib.stride_tricks.sliding_window_view(doubled, k, axis=-1)  # [p, row, i] = points i .. i + k - 1
    row = np.repeat(np.arange(e), n)
    root_planes = root.reshape(agents, 3, 1)

    def rolled_minus_root(p: int) -> np.ndarray:  # (A, K) contiguous: plane p of the rolled points - the root
        d = windows[p][row, start]
        d -= root_planes[:, p]
        return d

    rim_out = out[..., 3 : 3 + 3 * k]
    rim_out.shape = (agents, k, 3)  # a view (raises rather than copy)
    c, s = c.reshape(agents, 1), s.reshape(agents, 1)
    _turn_into(c, s, rolled_minus_root(0), rolled_minus_root(1), rim_out[..., 0], rim_out[..., 1])
    rim_out[..., 2] = rolled_minus_root(2)
    out[..., 3 + 3 * k :] = geo.as_f64(state.hand_vectors)
    return out


def object_obs(
    table_pos: np.ndarray,
    rim_world: np.ndarray,
    root_pos: np.ndarray,
    root_quat: np.ndarray,
    hand_pos: np.ndarray,
    roll_start: np.ndarray | None = None,
) -> np.ndarray:
    """Object token input (E, n, 201) (spec 4.2).

    Args: table_pos (E, 3); rim_world (E, 64, 3) perimeter points in index order; root_pos
    (E, n, 3); root_quat (E, n, 4); hand_pos (E, n, 2, 3) (left first); roll_start (E, n)
    optional perimeter index to put first instead of the nearest one (the CooHOI* baseline,
    spec 11, shows each agent its designated contact point this way: without it the agent
    could not tell which point the approach-angle reward asks for, having no teammate cues).
    """
    state = object_state(table_pos, rim_world, root_pos, root_quat, hand_pos, roll_start)
    return object_obs_from_state(state, rim_world)


def goal_obs(
    table_pos: np.ndarray, target_pos: np.ndarray, putdown: np.ndarray, root_quat: np.ndarray, hand_pos: np.ndarray
) -> np.ndarray:
    """Goal token input (E, n, 3) (spec 4.3), before the stage's goal multiplier.

    Before putdown: (target - c) in xy with z = 0; during putdown the target height is 0.78
    and the z component is 0.78 minus the higher of the agent's two hand heights.
    """
    table_pos, target = geo.as_f64(table_pos), geo.as_f64(target_pos)
    hands = geo.as_f64(hand_pos)
    e, n = hands.shape[:2]
    g = np.zeros((e, n, 3))
    g[..., :2] = (target[:, :2] - table_pos[:, :2])[:, None, :]
    put = np.asarray(putdown, dtype=bool)[:, None]
    g[..., 2] = np.where(put, PUTDOWN_GOAL_HEIGHT - hands[..., 2].max(axis=-1), 0.0)
    return geo.to_heading_frame(_heading_yaw(root_quat), g).astype(np.float32)


def teammate_obs(table_pos: np.ndarray, root_pos: np.ndarray, root_quat: np.ndarray) -> np.ndarray:
    """Teammate cues (E, n, n, 9) (spec 4.4), [e, i, j] = agent j seen by observer i.

    angle: atan2(u_i x u_j, u_i . u_j) with u = unit(root_xy - c_xy) (1); j's root minus i's
    root in i's heading frame, xy (2); inv(heading_i) * heading_j as 6D (6). Every block
    describes one agent j throughout (the reference's mixed ordering is not reproduced).
    """
    return teammate_obs_from_state(table_pos, root_pos, _heading_yaw(root_quat))


@lru_cache(maxsize=32)
def _pairs(n: int, include_self: bool) -> tuple[np.ndarray, np.ndarray]:
    """(observer i, agent j) of every teammate block, in the [i, j] order of the output:
    all n x n, or without each observer's own block (i != j)."""
    keep = np.ones((n, n), dtype=bool) if include_self else ~np.eye(n, dtype=bool)
    i, j = np.nonzero(keep)
    i.flags.writeable = j.flags.writeable = False  # shared by every call (the cache)
    return i, j


def teammate_obs_from_state(
    table_pos: np.ndarray, root_pos: np.ndarray, yaw: np.ndarray, include_self: bool = True
) -> np.ndarray:
    """`teammate_obs` from the roots' heading angles (E, n) (an `ObjectState`'s fields):
    (E, n, n, 9), or with `include_self=False` (E, n, n - 1, 9) without each observer's own
    block (what `drop_self` leaves, computed without it: the network sees only teammates).

    Written straight into the float32 output, one plane at a time over the (observer,
    agent) pairs laid out flat: the float64 operations of the plain form (the angle from
    `np.sum` of the unit vectors' products, `geometry.to_heading_frame` of the root
    differences, `rotations.quat_to_tan_norm` of `quat_about_axis(relative yaw, z)`) on the
    same operands, so the same bits, with the terms the z-axis quaternion makes constant
    (x = y = +0) folded: each stays an operation on signed zeros where its sign can show,
    and a factor 2 of a signed zero is left out (exact). Issue 36: the learner rebuilds
    these cues for every agent-step it receives; the pairs without the own blocks save
    their sine, cosine and arctangent (most of the cost); tests/unit/test_task_observations.py
    holds the plain form it must equal, signed zeros included."""
    table_pos, root, yaw = geo.as_f64(table_pos), geo.as_f64(root_pos), geo.as_f64(yaw)
    e, n = root.shape[:2]
    m = n if include_self else n - 1
    i, j = _pairs(n, include_self)
    out = np.empty((e, n, m, TEAMMATE_DIM), dtype=np.float32)
    flat = out.reshape(e, n * m, TEAMMATE_DIM)  # a view: pairs in [i, j] order
    rel = root[..., :2] - table_pos[:, None, :2]
    u = rel / np.maximum(np.linalg.norm(rel, axis=-1, keepdims=True), 1e-9)
    ux, uy = u[..., 0], u[..., 1]
    uix, uiy, ujx, ujy = ux[:, i], uy[:, i], ux[:, j], uy[:, j]  # observer i, agent j
    cross = uix * ujy
    tmp = uiy * ujx
    cross -= tmp
    dot = np.multiply(uix, ujx, out=uix)
    np.multiply(uiy, ujy, out=tmp)
    dot += tmp
    dot += 0.0  # np.sum starts from +0: a -0 product sum becomes +0 (arctan2 tells them apart)
    flat[..., 0] = np.arctan2(cross, dot, out=cross)
    # j's root minus i's root in i's heading frame (x, y only: z is not shown)
    rx, ry = root[..., 0], root[..., 1]
    c, s = np.cos(yaw), np.sin(yaw)
    _turn_into(c[:, i], s[:, i], rx[:, j] - rx[:, i], ry[:, j] - ry[:, i], flat[..., 1], flat[..., 2])
    # quat_to_tan_norm of (x, y, z, w) = (0, 0, sin(h), cos(h)), h = half the relative yaw
    half = yaw[:, j] - yaw[:, i]  # heading_j relative to heading_i
    half *= 0.5
    z = np.sin(half)
    w = np.cos(half, out=half)
    np.multiply(z, z, out=tmp)  # 1 - 2 (y y + z z), with y y + z z = z z (+0 + a square)
    tmp *= 2.0
    np.subtract(1.0, tmp, out=tmp)
    flat[..., 3] = tmp
    np.multiply(w, z, out=tmp)  # 2 (x y + w z), x y = +0
    tmp += 0.0
    tmp *= 2.0
    flat[..., 4] = tmp
    zero_z = np.multiply(0.0, z, out=z)  # x * z and w * y: zeros carrying the signs of z and w
    zero_w = np.multiply(w, 0.0, out=w)
    np.subtract(zero_z, zero_w, out=tmp)  # 2 (x z - w y), and 2 (y z - w x) is the same
    flat[..., 5] = tmp
    flat[..., 7] = tmp
    np.add(zero_z, zero_w, out=tmp)  # 2 (x z + w y)
    flat[..., 6] = tmp
    flat[..., 8] = 1.0  # 1 - 2 (x x + y y) = 1 - 2 (+0)
    return out


def observer_first(teammates: np.ndarray) -> np.ndarray:
    """(E, n, n, 9) in index order -> the same blocks with each observer's own block first and
    the others in ascending index (the conformance `out_task_obs` teammate layout)."""
    n = teammates.shape[1]
    order = np.array([[i] + [j for j in range(n) if j != i] for i in range(n)])  # (n, n)
    return np.take_along_axis(teammates, order[None, :, :, None], axis=2)


def drop_self(teammates: np.ndarray) -> np.ndarray:
    """(E, n, n, 9) -> (E, n, n - 1, 9): remove each observer's own block (the network sees
    only teammates; for n = 1 the result has zero teammate tokens)."""
    e, n = teammates.shape[:2]
    if teammates.shape[2] != n:
        raise ValueError(f"teammates must be (E, n, n, 9), got {teammates.shape}")
    keep = ~np.eye(n, dtype=bool)
    return teammates[:, keep].reshape(e, n, n - 1, teammates.shape[-1])


def task_obs(
    table_pos: np.ndarray,
    rim_world: np.ndarray,
    root_pos: np.ndarray,
    root_quat: np.ndarray,
    hand_pos: np.ndarray,
    target_pos: np.ndarray,
    putdown: np.ndarray,
    roll_start: np.ndarray | None = None,
) -> TaskObs:
    """All task observation parts (spec 4.2 - 4.4); `rim_world` (E, 64, 3) from
    `geometry.perimeter_to_world` (the environment computes it once per step); `roll_start`
    as in `object_obs` (None: the nearest point first, spec 4.2)."""
    state = object_state(table_pos, rim_world, root_pos, root_quat, hand_pos, roll_start)
    return TaskObs(
        object=object_obs_from_state(state, rim_world),
        goal=goal_obs(table_pos, target_pos, putdown, root_quat, hand_pos),
        teammates=teammate_obs_from_state(state.table_pos, state.root_pos, state.yaw),
        state=state,
    )


def task_obs_from_arrays(data: dict[str, np.ndarray]) -> TaskObs:
    """`task_obs` from the conformance layout (`in_table_kind`, `in_table_size`, ...)."""
    pts, nrm, _ = geo.perimeter_points_batch(data["in_table_kind"], data["in_table_size"])
    rim, _ = geo.perimeter_to_world(pts, nrm, geo.as_f64(data["in_table_pos"]), geo.as_f64(data["in_table_quat"]))
    return task_obs(
        data["in_table_pos"],
        rim,
        data["in_root_pos"],
        data["in_root_quat"],
        data["in_hand_pos"],
        data["in_target_pos"],
        data["in_putdown"],
    )
