"""The compact wire forms (teamhoi.rl.wire): AMP windows as frames, the object token and the
teammate cues rebuilt from the object state, both exact, against the environment itself."""

from __future__ import annotations

import numpy as np
import pytest

from teamhoi.rl.wire import (
    frames_to_windows,
    object_state_columns,
    rebuild_object_columns,
    rebuild_windows,
    split_windows,
    windows_to_frames,
)


def env_rule_windows(frames: np.ndarray, reset: np.ndarray, dones: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Windows by the environment's rule, written independently of teamhoi.rl.wire: push the
    step's frame in front; after a done step, the window is 5 copies of the reset frame."""
    T, E, n, D = frames.shape
    window = first.copy()  # (E, n, 5, D) before step 0
    out = []
    for t in range(T):
        window[:, :, 1:] = window[:, :, :-1].copy()
        window[:, :, 0] = frames[t]
        out.append(window.copy())
        for e in np.flatnonzero(dones[t]):
            window[e] = reset[t, e][:, None, :]
    return np.stack(out)


@pytest.mark.parametrize("pattern", ["random", "first_and_last", "every_step", "none"])
def test_windows_rebuild_exactly_across_resets(pattern):
    rng = np.random.default_rng(1)
    T, E, n, D = 7, 4, 3, 5
    frames = rng.standard_normal((T, E, n, D)).astype(np.float32)
    reset = rng.standard_normal((T, E, n, D)).astype(np.float32)
    first = rng.standard_normal((E, n, 5, D)).astype(np.float32)
    dones = {
        "random": rng.random((T, E)) < 0.3,
        "none": np.zeros((T, E), bool),
        "every_step": np.ones((T, E), bool),
        "first_and_last": np.isin(np.arange(T), [0, T - 1])[:, None] & np.ones((T, E), bool),
    }[pattern]
    windows = env_rule_windows(frames, reset, dones, first)
    compact = split_windows(windows, dones)
    assert compact.reset_frames.shape == (int(dones[:-1].sum()), n, D)
    assert np.array_equal(rebuild_windows(compact, dones), windows)
    flat = windows.reshape(T, E, n, 5 * D)
    assert np.array_equal(frames_to_windows(windows_to_frames(flat, dones, D), dones), flat)


def test_windows_not_made_by_the_rule_are_refused():
    rng = np.random.default_rng(2)
    windows = rng.standard_normal((4, 2, 1, 625)).astype(np.float32)
    with pytest.raises(ValueError, match="cannot travel as frames"):
        windows_to_frames(windows, np.zeros((4, 2), bool), 125)


def _roll_env(body: str, n: int, steps: int, task_variant: str = "teamhoi", table: str = "square"):
    from teamhoi.task.env import CarryEnv, EnvConfig

    env = CarryEnv(
        EnvConfig(
            team_size=n,
            table=table,
            stage="stage2",
            num_envs=3,
            body=body,
            seed=5,
            episode_length=4,
            task_variant=task_variant,
        )
    )
    obs = [env.reset().obs]
    dones = []
    rng = np.random.default_rng(0)
    for _ in range(steps):
        step = env.step(rng.uniform(-1, 1, (3, n, env.action_dim)).astype(np.float32))
        obs.append(step.obs)
        dones.append(step.done)
    return obs, np.array(dones)


@pytest.mark.parametrize(
    "body,n,variant,table",
    [
        ("mover", 3, "teamhoi", "square"),
        ("mover", 1, "teamhoi", "round"),
        ("mover", 2, "coohoi_star", "square"),
        ("humanoid", 2, "teamhoi", "square"),
    ],
)
def test_object_columns_rebuild_to_the_env_bits(body, n, variant, table):
    """Over steps with resets (episodes of 4 steps), the rebuilt object token and teammate
    cues are the environment's own, bit for bit."""
    obs, dones = _roll_env(body, n, 9, variant, table)
    assert dones.any()  # resets inside the recorded steps
    cols = [object_state_columns(o) for o in obs]
    stacked = {k: np.stack([c[k] for c in cols]) for k in cols[0]}
    objects, mates = rebuild_object_columns(table, **stacked)
    want_obj = np.stack([o.object for o in obs])
    want_mates = np.stack([o.teammates for o in obs])
    assert objects.dtype == want_obj.dtype and mates.shape == want_mates.shape
    assert np.array_equal(objects.view(np.uint32), want_obj.view(np.uint32))
    assert np.array_equal(mates.view(np.uint32), want_mates.view(np.uint32))


def test_object_state_columns_are_copies():
    obs, _ = _roll_env("mover", 2, 1)
    cols = object_state_columns(obs[-1])
    assert not any(np.shares_memory(cols["agent_roots"], getattr(obs[-1].object_state, f)) for f in ("root_pos", "yaw"))
    assert cols["table_pose"].dtype == np.float64 and cols["rim_roll"].dtype == np.uint8


def _stepwise_rebuild(table, table_pose, agent_roots, hand_vectors, rim_roll):
    """The rebuild one step at a time with the environment's (E, n) shapes (the form before
    issue 36, which called the environment's functions T times)."""
    from teamhoi.rl.wire import _table_perimeter
    from teamhoi.task import geometry as geo
    from teamhoi.task import observations as obs_mod

    pts, nrm = _table_perimeter(table)
    T, E, n = agent_roots.shape[:3]
    objects, mates = [], []
    for t in range(T):
        table_pos = np.ascontiguousarray(table_pose[t, :, :3])
        rim, _ = geo.perimeter_to_world(
            np.broadcast_to(pts, (E,) + pts.shape),
            np.broadcast_to(nrm, (E,) + nrm.shape),
            table_pos,
            np.ascontiguousarray(table_pose[t, :, 3:]),
        )
        state = obs_mod.ObjectState(
            table_pos=table_pos,
            root_pos=np.ascontiguousarray(agent_roots[t, ..., :3]),
            yaw=np.ascontiguousarray(agent_roots[t, ..., 3]),
            roll_start=rim_roll[t].astype(np.int64),
            hand_vectors=hand_vectors[t],
        )
        objects.append(obs_mod.object_obs_from_state(state, rim))
        mates.append(obs_mod.drop_self(obs_mod.teammate_obs_from_state(state.table_pos, state.root_pos, state.yaw)))
    return np.stack(objects), np.stack(mates)


@pytest.mark.parametrize("table,n,E", [("square", 8, 16), ("round", 3, 5), ("square", 1, 7)])
def test_one_call_rebuild_equals_the_step_by_step_one(table, n, E):
    """The rebuild over all T x E rows at once gives the bits of T calls over E rows."""
    from teamhoi.rl.wire import perimeter_count
    from teamhoi.rotations import Z_AXIS, quat_about_axis

    rng = np.random.default_rng(3)
    T = 32
    quat = quat_about_axis(rng.uniform(-np.pi, np.pi, (T, E)), Z_AXIS)
    quat = quat + rng.normal(0, 0.05, quat.shape)  # tilted tables too
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    cols = {
        "table_pose": np.concatenate([rng.normal(0, 2, (T, E, 3)), quat], axis=-1),
        "agent_roots": np.concatenate([rng.normal(0, 2, (T, E, n, 3)), rng.uniform(-4, 4, (T, E, n, 1))], axis=-1),
        "hand_vectors": rng.normal(0, 0.3, (T, E, n, 6)).astype(np.float32),
        "rim_roll": rng.integers(0, perimeter_count(table), (T, E, n)).astype(np.uint8),
    }
    objects, mates = rebuild_object_columns(table, **cols)
    want_obj, want_mates = _stepwise_rebuild(table, **cols)
    assert objects.shape == want_obj.shape and mates.shape == want_mates.shape
    assert np.array_equal(objects.view(np.uint32), want_obj.view(np.uint32))
    assert np.array_equal(mates.view(np.uint32), want_mates.view(np.uint32))
