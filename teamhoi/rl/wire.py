"""Compact forms of `RolloutChunk` columns that are functions of less data (docs/services.md
"Wire format"), and the functions that rebuild the columns from them, exactly.

AMP windows (spec 6). The environment keeps, per agent, a window of the last 5 AMP frames
(newest first): each step pushes the post-step frame in front, and a reset fills the window
of the reset environment with 5 copies of its reset frame (teamhoi.task.env,
`_push_windows` / `_restart_rows`). The window of step t is therefore

    window[t] = (frame[t], tail[t - 1][0:4])   with   tail[t - 1] = window[t - 1],
                                                or 4 copies of the reset frame when the
                                                environment was reset after step t - 1,

so a chunk's (T, E, n, 5 x D) windows are the T newest frames, the 4 older frames of the
first window (`history`) and one reset frame per reset inside the chunk (`reset_frames`, for
every done (t, e) with t < T - 1, in row-major (t, e) order; a reset after the last step
belongs to the next chunk's history). About 1/5 of the bytes, and the rebuild is a copy, so
exact. The same pair of functions serves the AMP frames (D = 125) and d_np (D = 1).

Object token and teammate cues (spec 4.2, 4.4). Both are functions of the table's pose, its
shape (from the chunk's table name) and, per agent, the root position and heading, the
perimeter index shown first and the 6 hand-vector values (`observations.ObjectState`). A
sampler records that state (`object_state_columns`, ~64 bytes per agent-step instead of
~1 KB at n = 8) and the learner rebuilds the two columns (`rebuild_object_columns`) with the
functions the environment computes them with (`observations.object_obs_from_state`,
`teammate_obs_from_state`), from float64 inputs, so the rebuilt values are the same bits.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from teamhoi.sim.tables import load_table
from teamhoi.task import geometry as geo
from teamhoi.task import observations as obs_mod


@dataclass
class WindowFrames:
    """The compact form of (T, E, n, F, D) newest-first windows (module docstring)."""

    frames: np.ndarray  # (T, E, n, D): the newest frame of every window
    history: np.ndarray  # (E, n, F - 1, D): the older frames of the first window
    reset_frames: np.ndarray  # (K, n, D): the reset frame of each done (t < T - 1, e), row-major


def reset_rows(dones: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t, e) of the resets whose frame lies inside the chunk: dones[t, e] with t < T - 1."""
    return np.nonzero(np.asarray(dones, dtype=bool)[:-1])


def split_windows(windows: np.ndarray, dones: np.ndarray) -> WindowFrames:
    """(T, E, n, F, D) windows + (T, E) dones -> WindowFrames (no check; see `windows_to_frames`)."""
    t, e = reset_rows(dones)
    return WindowFrames(
        frames=windows[:, :, :, 0].copy(),
        history=windows[0, :, :, 1:].copy(),
        reset_frames=windows[t + 1, e, :, 1].copy(),
    )


def rebuild_windows(compact: WindowFrames, dones: np.ndarray) -> np.ndarray:
    """WindowFrames + (T, E) dones -> the (T, E, n, F, D) newest-first windows."""
    frames = compact.frames
    T, E, n, D = frames.shape
    F = compact.history.shape[2] + 1
    out = np.empty((T, E, n, F, D), dtype=frames.dtype)
    out[:, :, :, 0] = frames
    out[0, :, :, 1:] = compact.history
    rt, re = reset_rows(dones)
    k = 0
    for t in range(1, T):
        out[t, :, :, 1:] = out[t - 1, :, :, :-1]
        stop = k + int(np.count_nonzero(rt == t - 1))
        if stop > k:  # environments reset after step t - 1: their tail is the reset frame
            out[t, re[k:stop], :, 1:] = compact.reset_frames[k:stop, :, None, :]
        k = stop
    return out


def windows_to_frames(windows: np.ndarray, dones: np.ndarray, frame_dim: int) -> WindowFrames:
    """Split flat (T, E, n, F x frame_dim) windows, checking that the rebuild gives them back
    exactly (windows not made by the environment's shift-and-reset rule are refused: sending
    them as frames would silently change what the discriminator trains on)."""
    T, E, n, W = windows.shape
    if W % frame_dim:
        raise ValueError(f"window width {W} is not a multiple of the frame width {frame_dim}")
    full = windows.reshape(T, E, n, W // frame_dim, frame_dim)
    compact = split_windows(full, dones)
    if not np.array_equal(rebuild_windows(compact, dones), full):
        raise ValueError(
            "windows do not follow the environment's newest-first shift with resets "
            "(teamhoi.rl.wire): they cannot travel as frames"
        )
    return compact


def frames_to_windows(compact: WindowFrames, dones: np.ndarray) -> np.ndarray:
    """Flat (T, E, n, F x D) windows from their WindowFrames."""
    w = rebuild_windows(compact, dones)
    return w.reshape(w.shape[:3] + (-1,))


# ---------------------------------------------------------------------------- object state

# The RolloutChunk columns of the object state (teamhoi.rl.columns), in order.
OBJECT_STATE_COLUMNS = ("table_pose", "agent_roots", "hand_vectors", "rim_roll")


def object_state_columns(obs) -> dict[str, np.ndarray]:
    """One step's object-state columns of an environment's observation (`env.AgentObs`):
    table_pose (E, 7) float64 position | quaternion; agent_roots (E, n, 4) float64 root
    position | heading yaw; hand_vectors (E, n, 6) float32; rim_roll (E, n) uint8. New
    arrays (the environment reuses its buffers)."""
    st = obs.object_state
    if st is None or obs.table_quat is None:
        raise ValueError("the observation carries no object state (AgentObs.object_state / table_quat)")
    if int(np.max(st.roll_start, initial=0)) > np.iinfo(np.uint8).max:
        raise ValueError(f"perimeter index {int(np.max(st.roll_start))} does not fit rim_roll's uint8")
    return {
        "table_pose": np.concatenate([st.table_pos, obs.table_quat], axis=-1).astype(np.float64),
        "agent_roots": np.concatenate([st.root_pos, st.yaw[..., None]], axis=-1).astype(np.float64),
        "hand_vectors": np.array(st.hand_vectors, dtype=np.float32),
        "rim_roll": np.asarray(st.roll_start).astype(np.uint8),
    }


@lru_cache(maxsize=64)
def _table_perimeter(table: str) -> tuple[np.ndarray, np.ndarray]:
    """Local perimeter points and normals of a table by name (spec 2), as the env has them."""

    spec = load_table(table)
    pts, nrm, _ = geo.perimeter_points(spec.kind, spec.size)
    return pts, nrm


def perimeter_count(table: str) -> int:
    """Number of perimeter points of a table (the range of rim_roll)."""
    return int(_table_perimeter(table)[0].shape[0])


def rebuild_object_columns(
    table: str, table_pose: np.ndarray, agent_roots: np.ndarray, hand_vectors: np.ndarray, rim_roll: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(obs_object (T, E, n, 201), obs_teammates (T, E, n, n - 1, 9)) float32 from the
    object-state columns (`object_state_columns`, stacked over T) of a chunk of `table`.

    With the environment's functions, in one call over all T x E rows: every one of them
    treats each environment row on its own (element-wise arithmetic, per-row 3 x 3
    matmuls, gathers), so the T steps of E environments are T x E environments and the
    values are the bits the environment computed step by step (tests/unit/test_rl_wire.py:
    against the environment, and against a step-by-step rebuild at T = 32, E = 16). One call instead of T: the decode cost per
    agent-step no longer carries T times the functions' fixed cost (issue 36)."""
    pts, _ = _table_perimeter(table)
    T, E, n = agent_roots.shape[:3]
    rows = T * E
    pts_local = np.broadcast_to(pts, (rows,) + pts.shape)  # as CarryEnv holds them, one per row
    pose = np.asarray(table_pose, dtype=np.float64).reshape(rows, -1)
    roots = np.asarray(agent_roots, dtype=np.float64).reshape(rows, n, -1)
    table_pos = np.ascontiguousarray(pose[:, :3])
    table_quat = np.ascontiguousarray(pose[:, 3:])
    rim = geo.perimeter_points_to_world(pts_local, table_pos, table_quat)
    state = obs_mod.ObjectState(
        table_pos=table_pos,
        root_pos=np.ascontiguousarray(roots[..., :3]),
        yaw=np.ascontiguousarray(roots[..., 3]),
        roll_start=np.asarray(rim_roll, dtype=np.int64).reshape(rows, n),
        hand_vectors=np.asarray(hand_vectors).reshape(rows, n, -1),
    )
    objects = obs_mod.object_obs_from_state(state, rim).reshape(T, E, n, obs_mod.OBJECT_DIM)
    mates = obs_mod.teammate_obs_from_state(state.table_pos, state.root_pos, state.yaw, include_self=False)
    return objects, mates.reshape(T, E, n, n - 1, obs_mod.TEAMMATE_DIM)
