"""Evaluation metrics of the carrying task (spec 10), pure numpy.

- success: the table centre came within 0.03 m (xy) of the target during the episode;
- distance: xy distance of the table centre to the target at episode end (0.03 if success);
- cooperative-time ratio over the transport window;
- mean absolute jerk of the 64 perimeter points over the transport window.

Two forms are offered: batch functions over recorded trajectories (`mean_abs_jerk`, used by
the conformance check) and `EpisodeTracker`, an incremental per-environment tracker the
environment updates every control step and finishes at episode end (O(1) memory per
environment: the last four perimeter-point positions and a few counters).

Transport window (spec 10), on the control-step timeline t = 0, 1, ...: it opens at the
first step where some hand is within 0.16 m of a perimeter point, the table centre is
above 0.86 m and the centre has moved more than 0.2 m (xy) from its position at reset; it
closes at the step where the putdown phase begins (or at the last step of the episode).
With start / end the opening / closing steps, the positions p_start .. p_end enter the jerk
(velocities v_t = (p_{t+1} - p_t) / dt for start <= t < end, conformance README) and the
steps start .. end - 1 enter the cooperative-time ratio.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teamhoi.task.geometry import as_f64

SUCCESS_DIST = 0.03  # spec 10 / spec 3 (putdown phase threshold)
COOP_HAND_DIST = 0.12  # both hands within 0.12 m of a perimeter point
WINDOW_HAND_DIST = 0.16  # transport window: some hand within 0.16 m of the table
WINDOW_MIN_HEIGHT = 0.86  # ... table centre above 0.86 m
WINDOW_MIN_TRAVEL = 0.2  # ... and moved more than 0.2 m in xy


# ---- batch functions ---------------------------------------------------------------------------


def mean_abs_jerk(rim_traj: np.ndarray, start: np.ndarray, end: np.ndarray, dt: float) -> np.ndarray:
    """Mean absolute jerk (E,) of perimeter-point trajectories (spec 10, conformance README).

    Args:
        rim_traj: (E, T, K, 3) perimeter points per control step.
        start, end: (E,) transport window on the position timeline.
        dt: finite-difference step (s).

    Velocities v_t = (p_{t+1} - p_t) / dt are counted where start <= t < end (and p_{t+1}
    exists); accelerations from consecutive counted velocities, jerks from consecutive
    counted accelerations; the result is the mean of |jerk| over counted steps, points and
    axes, and 0 where no jerk is counted.
    """
    traj = as_f64(rim_traj)
    e, t_len = traj.shape[:2]
    start = np.asarray(start).reshape(e)
    end = np.asarray(end).reshape(e)
    if dt <= 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    vel = np.diff(traj, axis=1) / dt  # (E, T-1, K, 3), v_t for t = 0 .. T-2
    jerk = np.diff(vel, n=2, axis=1) / (dt * dt)  # j_t from v_t, v_{t+1}, v_{t+2}
    t = np.arange(jerk.shape[1])
    # j_t is counted when v_t, v_{t+1}, v_{t+2} are all counted: start <= t and t + 2 < end.
    counted = (t[None, :] >= start[:, None]) & (t[None, :] + 2 < end[:, None])
    per_step = np.abs(jerk).mean(axis=(2, 3))  # (E, T-3)
    num = np.where(counted, per_step, 0.0).sum(axis=1)
    cnt = counted.sum(axis=1)
    return np.where(cnt > 0, num / np.maximum(cnt, 1), 0.0)


def success(min_dist_xy: np.ndarray) -> np.ndarray:
    """Success (spec 10): the centre came within 0.03 m (xy) of the target at some step."""
    return np.asarray(min_dist_xy) < SUCCESS_DIST


def final_distance(dist_xy_end: np.ndarray, succeeded: np.ndarray) -> np.ndarray:
    """Distance to target d (spec 10): xy distance at episode end; 0.03 for successes."""
    return np.where(succeeded, SUCCESS_DIST, dist_xy_end)


def cooperative_step(hand_dist: np.ndarray, touching: np.ndarray) -> np.ndarray:
    """(E,) bool: every agent has both hands within 0.12 m of a perimeter point AND some
    hand/forearm touches the table (spec 10). hand_dist (E, n, 2); touching (E,) bool (from
    the simulator's contacts)."""
    return (as_f64(hand_dist) < COOP_HAND_DIST).all(axis=(1, 2)) & np.asarray(touching, dtype=bool)


def cooperative_time_ratio(coop: np.ndarray, in_window: np.ndarray) -> np.ndarray:
    """Fraction (E,) of window steps that were cooperative; nan without a window.
    coop, in_window: (E, T) bool."""
    n = in_window.sum(axis=1)
    k = (coop & in_window).sum(axis=1)
    return np.where(n > 0, k / np.maximum(n, 1), np.nan)


def window_open_condition(hand_dist: np.ndarray, table_pos: np.ndarray, table_start_xy: np.ndarray) -> np.ndarray:
    """(E,) bool: the transport window may open at this step (spec 10): some hand within
    0.16 m of the table, centre above 0.86 m, moved more than 0.2 m (xy) since reset."""
    table_pos = as_f64(table_pos)
    near = (as_f64(hand_dist) < WINDOW_HAND_DIST).any(axis=(1, 2))
    high = table_pos[:, 2] > WINDOW_MIN_HEIGHT
    moved = np.linalg.norm(table_pos[:, :2] - as_f64(table_start_xy), axis=-1) > WINDOW_MIN_TRAVEL
    return near & high & moved


# ---- incremental tracker -------------------------------------------------------------------------


@dataclass
class EpisodeMetrics:
    """Metrics of one finished episode (docs/INTERFACES.md, spec 10)."""

    env_index: int
    team_size: int
    table: str
    length: int  # control steps in the episode
    success: bool
    distance: float  # m, 0.03 for successes
    coop_ratio: float  # nan without a transport window
    mean_abs_jerk: float  # m/s^3, nan without a transport window (such episodes are left out)
    return_mean: float  # undiscounted task return, mean over the agents
    fell: bool = False  # the episode ended by an agent's fall (spec 3), set by the environment


class EpisodeTracker:
    """Spec 10 metrics of E environments, updated once per control step.

    Call `reset(env_ids, table_pos)` when environments (re)start, `update(...)` after every
    step with the post-step, pre-reset state, and `finish(env_ids)` for environments whose
    episode ended in that step (before `reset` of the same ids). The jerk keeps only the last
    four perimeter-point positions per environment and sums |jerk| as the window advances,
    which gives exactly `mean_abs_jerk` of the recorded trajectory.
    """

    def __init__(self, num_envs: int, team_size: int, table: str, dt: float, num_points: int = 64):
        if num_envs < 1 or team_size < 1:
            raise ValueError(f"num_envs and team_size must be >= 1, got {num_envs}, {team_size}")
        if dt <= 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self.num_envs, self.team_size, self.table, self.dt = num_envs, team_size, table, float(dt)
        e, k = num_envs, num_points
        self._hist = np.zeros((e, 4, k, 3))  # last four positions inside the window, newest last
        self._hist_len = np.zeros(e, dtype=np.int64)
        self._jerk_sum = np.zeros(e)
        self._jerk_cnt = np.zeros(e, dtype=np.int64)
        self._window_open = np.zeros(e, dtype=bool)
        self._window_done = np.zeros(e, dtype=bool)  # closed by the putdown phase
        self._coop_steps = np.zeros(e, dtype=np.int64)
        self._window_steps = np.zeros(e, dtype=np.int64)
        self._length = np.zeros(e, dtype=np.int64)
        self._min_dist = np.full(e, np.inf)
        self._last_dist = np.full(e, np.nan)
        self._return = np.zeros((e, team_size))
        self._start_xy = np.zeros((e, 2))

    def regroup(self, keep: np.ndarray, add: int) -> None:
        """Keep the rows `keep` (in that order) and append `add` rows, to be `reset` by the
        caller (CarryEnv.regroup); the kept rows' episodes continue."""
        keep = np.asarray(keep, dtype=np.int64)
        for name, value in list(vars(self).items()):
            if isinstance(value, np.ndarray) and value.shape[:1] == (self.num_envs,):
                setattr(self, name, np.concatenate([value[keep], np.zeros((add,) + value.shape[1:], value.dtype)]))
        self.num_envs = len(keep) + int(add)

    def reset(self, env_ids: np.ndarray, table_pos: np.ndarray) -> None:
        """Start new episodes for `env_ids`; table_pos (len(env_ids), 3) at reset."""
        ids = np.asarray(env_ids, dtype=np.int64)
        self._hist_len[ids] = 0
        self._jerk_sum[ids] = 0.0
        self._jerk_cnt[ids] = 0
        self._window_open[ids] = False
        self._window_done[ids] = False
        self._coop_steps[ids] = 0
        self._window_steps[ids] = 0
        self._length[ids] = 0
        self._min_dist[ids] = np.inf
        self._last_dist[ids] = np.nan
        self._return[ids] = 0.0
        self._start_xy[ids] = as_f64(table_pos)[:, :2]

    def _push_position(self, mask: np.ndarray, rim: np.ndarray) -> None:
        """Append this step's perimeter points to the history of `mask` envs, and add the
        jerk that the newest four positions complete."""
        if not mask.any():
            return
        ids = np.flatnonzero(mask)
        self._hist[ids, :-1] = self._hist[ids, 1:]
        self._hist[ids, -1] = rim[ids]
        self._hist_len[ids] += 1
        full = ids[self._hist_len[ids] >= 4]
        if full.size:
            p = self._hist[full]  # (m, 4, K, 3): p_{t-3} .. p_t
            jerk = (p[:, 3] - 3 * p[:, 2] + 3 * p[:, 1] - p[:, 0]) / self.dt**3
            self._jerk_sum[full] += np.abs(jerk).mean(axis=(1, 2))
            self._jerk_cnt[full] += 1

    def update(
        self,
        *,
        table_pos: np.ndarray,
        target_pos: np.ndarray,
        rim_world: np.ndarray,
        hand_dist: np.ndarray,
        touching: np.ndarray,
        putdown: np.ndarray,
        task_reward: np.ndarray,
    ) -> None:
        """Account one control step of all environments.

        Args: table_pos (E, 3); target_pos (E, 3); rim_world (E, K, 3); hand_dist (E, n, 2)
        distance of each hand to its nearest perimeter point; touching (E,) some hand or
        forearm touches the table (simulator contacts); putdown (E,) the putdown phase is on
        (after this step); task_reward (E, n).
        """
        table_pos, rim = as_f64(table_pos), as_f64(rim_world)
        putdown = np.asarray(putdown, dtype=bool)
        self._length += 1
        self._return += as_f64(task_reward)
        dist = np.linalg.norm(as_f64(target_pos)[:, :2] - table_pos[:, :2], axis=-1)
        self._min_dist = np.minimum(self._min_dist, dist)
        self._last_dist = dist
        # Window state machine: open once the condition first holds (not after it closed).
        can_open = ~self._window_open & ~self._window_done
        opening = can_open & window_open_condition(hand_dist, table_pos, self._start_xy)
        self._window_open |= opening
        closing = self._window_open & putdown  # this step is the window's end (position p_end)
        active = self._window_open & ~closing  # steps start .. end - 1
        coop = cooperative_step(hand_dist, touching)
        self._window_steps += active
        self._coop_steps += active & coop
        self._push_position(self._window_open, rim)
        self._window_open &= ~closing
        self._window_done |= closing

    def finish(self, env_ids: np.ndarray) -> list[EpisodeMetrics]:
        """Metrics of the episodes of `env_ids` that ended at the last `update`."""
        out = []
        for i in np.asarray(env_ids, dtype=np.int64).tolist():
            had_window = bool(self._window_open[i] or self._window_done[i])
            ok = bool(self._min_dist[i] < SUCCESS_DIST)
            if not had_window:
                jerk = float("nan")  # left out of the jerk average (spec 10)
            elif self._jerk_cnt[i] == 0:
                jerk = 0.0  # a window too short for a third difference: 0, as `mean_abs_jerk`
            else:
                jerk = float(self._jerk_sum[i] / self._jerk_cnt[i])
            coop = self._coop_steps[i] / self._window_steps[i] if self._window_steps[i] > 0 else float("nan")
            out.append(
                EpisodeMetrics(
                    env_index=i,
                    team_size=self.team_size,
                    table=self.table,
                    length=int(self._length[i]),
                    success=ok,
                    distance=float(SUCCESS_DIST if ok else self._last_dist[i]),
                    coop_ratio=float(coop),
                    mean_abs_jerk=float(jerk),
                    return_mean=float(self._return[i].mean()),
                )
            )
        return out
