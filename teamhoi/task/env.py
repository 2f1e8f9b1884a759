"""The cooperative carrying environment, vectorised over E environments of one team size.

`CarryEnv(EnvConfig(...))` holds ONE compiled MjModel (n agents + one table, spec 2/3) and E
MjData. `reset()` / `step(actions)` return an `EnvStep` (docs/INTERFACES.md, "Environment").
Per control step (30 Hz, spec 1):

1. actions (E, n, A) in [-1, 1] -> the body's controls (`_apply_actions`; PD targets for
   the humanoid, spec 1, or mover velocity commands);
2. physics: `substeps` mj_step per environment, then (in the same loop, while that MjData is
   in cache) the kinematics / com / velocity stages once more so positions and velocities
   describe the same (post-step) instant, and the copy of the fields the task reads
   (`_physics`);
3. state read for every environment at once (`_read`, the body's `kinematics`);
4. task bookkeeping: step count and putdown phase flag (spec 3, `_advance_episodes`);
5. task rewards via teamhoi.task.rewards.compute_rewards with the stage's weights (spec 5/9,
   `_rewards`);
6. termination (spec 3, `_terminated`) and truncation, per-episode metrics (spec 10,
   `_track`, `_finish_episodes`) and auto-reset of finished environments (`_auto_reset`);
7. the AMP frame and d_np windows (spec 6, `_push_windows`) and the observations (`_observe`)
   of the returned state: for an environment reset in this step, the first of its new episode
   (`_restart_rows`).

The body is an AgentBody (teamhoi.sim.body) looked up by `EnvConfig.body` in the registry
teamhoi.sim.bodies: this module never asks which body it drives.

Everything after the physics is numpy over (E, n, ...) arrays: the only Python loops are over
environments for the C calls (mj_step, copies) and over the few environments that need a
contact query (fall test candidates, open transport windows) or a reset.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from teamhoi.constants import GOAL_DISTANCE_RANGE
from teamhoi.motion.amp import AMP_FRAME_DIM, AMP_WINDOW, amp_frames_from_body_state
from teamhoi.sim.bodies import body_class, build_scene_spec
from teamhoi.sim.body import AgentBody
from teamhoi.sim.mover import HAND_FORWARD, set_grip_height, set_hand_forward, set_hand_gain
from teamhoi.sim.raw_state import RawStateBuffers, refresh_kinematics
from teamhoi.sim.scene import CONTROL_DT, set_table_leg_friction
from teamhoi.sim.state import AgentKinematics, BodyState, TableState
from teamhoi.sim.tables import TableSpec, load_table
from teamhoi.task import geometry as geo
from teamhoi.task import observations as obs_mod
from teamhoi.task.env_config import EnvConfig
from teamhoi.task.metrics import EpisodeMetrics, EpisodeTracker
from teamhoi.task.rewards import (
    TERM_NAMES,
    PerimeterWorld,
    RewardInputs,
    RewardTerms,
    RewardWeights,
    compute_rewards,
    coohoi_assign_contact_points,
    coohoi_fixed_contact_points,
)

log = logging.getLogger(__name__)


# spec 3: reset distribution
SPAWN_RADIUS = 8.0
SPAWN_MIN_SEPARATION = 0.4
TABLE_RESET_HEIGHT = 0.85
TARGET_HEIGHT = 0.94
MAX_SPAWN_TRIES = 10_000
# spec 3: termination
TABLE_MIN_HEIGHT = 0.82 - 0.12
TABLE_MAX_HEIGHT = 1.30
# Spec 3's older text: no fall termination in a new episode's first two steps, table test
# included. The run config's default is the reference's one step (EnvSettings.fall_grace_steps);
# `teamhoi eval`, the RLlib wrapper and `bench env` keep this setting explicitly.
NO_TERMINATION_STEPS = 2
PUTDOWN_RADIUS = 0.03
_DIVERGENCE_WARNINGS = [
    int(w)
    for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC)
]
COOP_HAND_DIST = 0.12  # spec 10: t_coop needs every hand this close (metrics.cooperative_step)


# ---------------------------------------------------------------------------------------------
# Configuration and result types
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObsDims:
    proprio: int
    object: int = obs_mod.OBJECT_DIM
    goal: int = obs_mod.GOAL_DIM
    teammate: int = obs_mod.TEAMMATE_DIM


@dataclass
class AgentObs:
    proprio: np.ndarray  # (E, n, P)
    object: np.ndarray  # (E, n, 201)
    goal: np.ndarray  # (E, n, 3), scaled by the stage's goal multiplier
    teammates: np.ndarray  # (E, n, n-1, 9), self dropped
    # What `object` and `teammates` are functions of, with the table's orientation (E, 4):
    # the compact form a sampler ships instead of them (teamhoi.rl.wire)
    object_state: obs_mod.ObjectState | None = None
    table_quat: np.ndarray | None = None


@dataclass
class EnvStep:
    obs: AgentObs
    rewards: RewardTerms
    task_reward: np.ndarray  # (E, n) = rewards.total
    terminated: np.ndarray  # (E,) bool
    truncated: np.ndarray  # (E,) bool
    done: np.ndarray  # (E,) bool = terminated | truncated
    np_dist: np.ndarray  # (E, n) post-step, pre-reset
    amp_window: np.ndarray | None  # (E, n, 5, 125) newest first; None for the mover
    np_dist_window: np.ndarray  # (E, n, 5)
    episode_metrics: list[EpisodeMetrics] = field(default_factory=list)
    # Observations of the post-step state BEFORE the auto-reset, set on steps where some
    # environment was truncated (time limit) and reset: what a sampler needs to bootstrap
    # the value of a truncated episode (rows of the other environments equal `obs`).
    final_obs: AgentObs | None = None


@dataclass(frozen=True)
class EnvState:
    """The state the last `reset()` / `step()` returned observations of (after any auto-reset),
    as the task reads it: `CarryEnv.state`, or `CarryEnv.read_state()` read afresh from the
    MjData. Its arrays are the environment's own, valid until the next step: read, do not write.
    """

    agents: AgentKinematics  # (E, n, ...): root position / rotation, hands, proprio or skeleton
    table: TableState  # (E, ...): the table's centre pose and velocities
    rim: np.ndarray  # (E, K, 3) the table's perimeter points in the world (spec 2)
    rim_normals: np.ndarray  # (E, K, 2) their inward normals
    perimeter_local: np.ndarray  # (K, 3) the perimeter points in the table's frame


# Checkpoints name the environments' classes (teamhoi.rl.plain_state); older ones (pickled,
# refused by --resume but read by tools) written before the AgentBody interface hold env._kin
# under this name.
_Kinematics = AgentKinematics


def _zero_terms(np_dist: np.ndarray, hand_dist: np.ndarray) -> RewardTerms:
    e, n = np_dist.shape
    z = np.zeros((e, n), dtype=np.float32)
    return RewardTerms(
        **{k: z.copy() for k in TERM_NAMES + ("total",)},
        np_dist=np_dist.astype(np.float32),
        hand_dist=hand_dist.astype(np.float32),
        hand_contact=(hand_dist < 0.04).astype(np.float32),
        computed=(),
    )


def _scaled_table(table: TableSpec, mass_scale: float) -> TableSpec:
    """The table with its top and leg masses multiplied by `mass_scale` (spec 11 stage 1)."""
    if mass_scale == 1.0:
        return table
    log.info("table %s: masses scaled by %.3g (EnvConfig.table_mass_scale)", table.name, mass_scale)
    return dataclasses.replace(table, top_mass=table.top_mass * mass_scale, leg_mass=table.leg_mass * mass_scale)


# ---------------------------------------------------------------------------------------------
# Reset distribution (spec 3)
# ---------------------------------------------------------------------------------------------


def sample_spawn_angles(
    rng: np.random.Generator, n: int, radius: float = SPAWN_RADIUS, min_sep: float = SPAWN_MIN_SEPARATION
) -> np.ndarray:
    """n uniform angles on the spawn circle, resampled until every pair of agents is at least
    `min_sep` apart (chord length 2 r sin(dtheta / 2), spec 3)."""
    for _ in range(MAX_SPAWN_TRIES):
        th = rng.uniform(-np.pi, np.pi, size=n)
        if n == 1:
            return th
        d = np.abs(th[:, None] - th[None, :])
        chord = 2.0 * radius * np.sin(0.5 * d)
        np.fill_diagonal(chord, np.inf)
        if chord.min() >= min_sep:
            return th
    raise RuntimeError(
        f"could not place {n} agents {min_sep} m apart on a {radius} m circle in {MAX_SPAWN_TRIES} tries"
    )


def sample_spawn_positions(rng: np.random.Generator, n: int, min_sep: float = SPAWN_MIN_SEPARATION) -> np.ndarray:
    """(n, 2) spawn xy about the table centre: uniform angles on spec 3's 8 m circle
    (`sample_spawn_angles`)."""
    th = sample_spawn_angles(rng, n, SPAWN_RADIUS, min_sep)
    return SPAWN_RADIUS * np.stack([np.cos(th), np.sin(th)], axis=-1)


def sample_goal(
    rng: np.random.Generator, start_xy: np.ndarray, distance_range: tuple[float, float] = GOAL_DISTANCE_RANGE
) -> np.ndarray:
    """Goal of the table centre: uniform direction, distance uniform in `distance_range`
    (spec 3: 3..10 m)."""
    phi = rng.uniform(-np.pi, np.pi)
    dist = rng.uniform(*distance_range)
    return np.array([start_xy[0] + dist * np.cos(phi), start_xy[1] + dist * np.sin(phi), TARGET_HEIGHT])


# ---------------------------------------------------------------------------------------------
# Environment
# ---------------------------------------------------------------------------------------------


class CarryEnv:
    """E environments of n agents carrying one table each (see module docstring)."""

    def __init__(self, cfg: EnvConfig):
        cfg.validate()
        self.cfg = cfg
        self.num_envs = E = int(cfg.num_envs)
        self.team_size = n = int(cfg.team_size)
        self.table: TableSpec = _scaled_table(load_table(cfg.table), float(cfg.table_mass_scale))
        self.episode_length = cfg.resolved_episode_length
        # The weights compute_rewards uses each step: the stage's (spec 9), terms named in
        # cfg.reward_weights replaced (envs.reward_weights).
        self.weights = RewardWeights.for_config(cfg.stage, cfg.reward_weights)
        body_cls = body_class(cfg.body)
        self.physics = body_cls.physics
        self.rng = np.random.default_rng(cfg.seed)
        self.goal_distance_range: tuple[float, float] = (
            GOAL_DISTANCE_RANGE if cfg.goal_distance_range is None else tuple(cfg.goal_distance_range)
        )

        scene = build_scene_spec(n, self.table, cfg.body)
        if cfg.table_leg_friction is not None:
            set_table_leg_friction(scene, float(cfg.table_leg_friction))
            log.info(
                "table legs: friction %.3g in every contact (EnvConfig.table_leg_friction)", cfg.table_leg_friction
            )
        if cfg.mover_hand_gain != 1.0:
            set_hand_gain(scene, float(cfg.mover_hand_gain))
            log.info("mover hands: servo kp and kv x %.3g (EnvConfig.mover_hand_gain)", cfg.mover_hand_gain)
        if cfg.mover_hand_forward != HAND_FORWARD:
            set_hand_forward(scene, float(cfg.mover_hand_forward))
            log.info("mover hands: %.3g m in front of the root (EnvConfig.mover_hand_forward)", cfg.mover_hand_forward)
        if cfg.mover_grip_height != 0.0:
            set_grip_height(scene, float(cfg.mover_grip_height))
            log.info(
                "mover hands: grip point %.3g m above the sphere centre (EnvConfig.mover_grip_height)",
                cfg.mover_grip_height,
            )
        self.model = scene.compile()
        self.datas = [mujoco.MjData(self.model) for _ in range(E)]
        self.raw = RawStateBuffers(self.model, E)
        self.agents: AgentBody = body_cls.create(self.model, n, E)
        self._table_body = self.agents.layout.table_body
        self._table_qpos = self.agents.layout.table_qpos
        self._table_geoms = self.agents.table_geoms()
        self._touch_geoms = self.agents.touch_geoms()  # spec 10: hands (and forearms) on the table

        # table geometry (spec 2), constant per env
        pts = self._table_rows(E)
        # CooHOI* (spec 11): n fixed contact points; each episode assigns them one-to-one
        # to the agents at reset (both sorted counter-clockwise from the bottom-left).
        self.coohoi = cfg.task_variant == "coohoi_star"
        self._coohoi_points = coohoi_fixed_contact_points(pts, n) if self.coohoi else None
        self.designated_idx = np.zeros((E, n), dtype=np.int64)  # used only by CooHOI*

        # per-environment episode state
        self.target = np.zeros((E, 3))
        self.putdown = np.zeros(E, dtype=bool)
        self.step_count = np.zeros(E, dtype=np.int64)
        self._needs_reset = np.zeros(E, dtype=bool)
        self.prev_root_pos = np.zeros((E, n, 3))
        self.np_window = np.zeros((E, n, AMP_WINDOW), dtype=np.float32)
        self.amp_window = np.zeros((E, n, AMP_WINDOW, AMP_FRAME_DIM), dtype=np.float32) if self.agents.has_amp else None
        self.tracker = EpisodeTracker(E, n, self.table.name, CONTROL_DT)  # spec 10
        self._action_rng = np.random.default_rng([cfg.seed, 1])
        self._kin: AgentKinematics | None = None
        # wall and CPU (this thread's) time spent inside mj_step (the raw physics of this env's
        # own states), for `teamhoi bench env`; two perf_counter and two thread_time calls per
        # environment and step. CPU time is the figure a shared machine does not spoil.
        self.physics_seconds = 0.0
        self.physics_cpu_seconds = 0.0
        self.diverged = 0  # episodes ended because the physics diverged (see _check_divergence)
        self._warning_counts = np.zeros(E, dtype=np.int64)
        self._diverged_now = np.zeros(E, dtype=bool)
        self._fell_now = np.zeros(E, dtype=bool)  # an agent fell this step (past the grace steps)
        self._table_state: TableState | None = None

    def _table_rows(self, E: int) -> np.ndarray:
        """The table's geometry (spec 2) repeated for E environments; returns the local
        perimeter points."""
        self._kind_code = np.full(E, geo.table_kind_code(self.table.kind), dtype=np.int64)
        self._size = np.tile(np.array(self.table.size, dtype=np.float64), (E, 1))
        pts, nrm, span = geo.perimeter_points(self.table.kind, self.table.size)
        self._pts_local = np.broadcast_to(pts, (E,) + pts.shape)
        self._nrm_local = np.broadcast_to(nrm, (E,) + nrm.shape)
        self._span = np.broadcast_to(span, (E,) + span.shape)
        return pts

    # ---- dimensions ---------------------------------------------------------------------------

    @property
    def obs_dims(self) -> ObsDims:
        return ObsDims(proprio=self.agents.proprio_dim)

    @property
    def action_dim(self) -> int:
        return self.agents.action_dim

    # ---- state --------------------------------------------------------------------------------

    def _read(self, envs: np.ndarray | None = None, raw_ready: bool = False) -> tuple[AgentKinematics, TableState]:
        """Kinematics and table state of every environment (envs None), or of only `envs`
        (then the returned arrays hold just those rows, in that order). raw_ready: the raw
        buffers already hold the current state (copied by `_physics`)."""
        if not raw_ready:
            self.raw.read(self.datas, envs)
        raw = self.raw if envs is None else self.raw.subset(envs)
        return self.agents.kinematics(raw), self.agents.table_state(raw)

    @property
    def state(self) -> EnvState:
        """The state of the last reset() / step() (`EnvState`); RuntimeError before reset()."""
        if self._kin is None:
            raise RuntimeError("call reset() before reading CarryEnv.state")
        return self._state_of(self._kin, self._table_state)

    def read_state(self) -> EnvState:
        """The state read now from the MjData (what `state` holds unless the MjData were
        written since the last step, e.g. by a test or a tool)."""
        return self._state_of(*self._read())

    def observe(self, state: EnvState) -> AgentObs:
        """The observations (spec 4) of `state` with this env's targets and episode phase."""
        return self._observe(dataclasses.replace(state.agents), state.table, state.rim)

    def _state_of(self, kin: AgentKinematics, table: TableState) -> EnvState:
        rim, normals = self._perimeter_world(table)
        return EnvState(agents=kin, table=table, rim=rim, rim_normals=normals, perimeter_local=self._pts_local[0])

    def _rim_world(self, table: TableState) -> np.ndarray:
        return self._perimeter_world(table)[0]

    def _perimeter_world(self, table: TableState) -> tuple[np.ndarray, np.ndarray]:
        """World perimeter points (rows, K, 3) and inward normals (rows, K, 2) (spec 2)."""
        k = table.pos.shape[0]  # all environments, or a reset subset
        return geo.perimeter_to_world(
            self._pts_local[:k], self._nrm_local[:k], geo.as_f64(table.pos), geo.as_f64(table.quat)
        )

    def _observe(self, kin: AgentKinematics, table: TableState, rim: np.ndarray) -> AgentObs:
        # CooHOI*: each agent sees the perimeter rolled to its designated point (object_obs)
        roll = self.designated_idx if self.coohoi else None
        t = obs_mod.task_obs(
            table.pos, rim, kin.root_pos, kin.root_quat, kin.hand_pos, self.target, self.putdown, roll_start=roll
        )
        # The goal OBSERVATION is the real goal in every stage; the stage's multiplier (spec 4.3 / 9)
        # scales only the goal TOKEN inside the network (teamhoi.nn.tokenizers), as the reference
        # does. Zeroing it here too would teach the goal normaliser mean 0 and variance ~0 in
        # stage 1, which `--init-from` carries into stage 2, where real goals then saturate at +-5.
        goal = t.goal
        if kin.proprio is None:  # a body with a skeleton: spec 4.1 proprioception from it
            kin.proprio = obs_mod.proprio(kin.body)
        return AgentObs(
            proprio=kin.proprio.astype(np.float32, copy=False),
            object=t.object,
            goal=goal.astype(np.float32, copy=False),
            teammates=obs_mod.drop_self(t.teammates),
            object_state=t.state,
            table_quat=np.array(table.quat, dtype=np.float64),
        )

    def _amp_frames(self, body: BodyState) -> np.ndarray:
        """(rows, n, 125) AMP frames (spec 6), newest-first windows are kept by the env;
        clamped to +-amp_frame_clip when set (the reference clamps its agent frames at 10)."""
        frames = amp_frames_from_body_state(body)
        clip = self.cfg.amp_frame_clip
        return frames if clip is None else np.clip(frames, -clip, clip)

    # ---- reset --------------------------------------------------------------------------------

    def _reset_envs(self, envs: np.ndarray) -> None:
        """Spec 3 reset of the given environments (physics state and episode bookkeeping)."""
        n = self.team_size
        table_pos = np.array([0.0, 0.0, TABLE_RESET_HEIGHT])
        for e in envs:
            root_xy = sample_spawn_positions(self.rng, n) + table_pos[:2]
            yaw = self.rng.uniform(-np.pi, np.pi, size=n)
            self.target[e] = sample_goal(self.rng, table_pos[:2], self.goal_distance_range)
            if self.coohoi:
                self.designated_idx[e] = self._assign_designated(root_xy, table_pos)
            self.agents.write_reset(self.datas[e], root_xy, yaw, table_pos)
        self.putdown[envs] = False
        self.step_count[envs] = 0
        self._warning_counts[envs] = 0  # mj_resetData cleared the MuJoCo warning counters
        self._needs_reset[envs] = False
        self.tracker.reset(envs, np.tile(table_pos, (len(envs), 1)))

    def _assign_designated(self, root_xy: np.ndarray, table_pos: np.ndarray) -> np.ndarray:
        """(n,) perimeter index designated to each agent for the episode (CooHOI*, spec 11),
        from the spawn positions and the reset pose of the table (upright, zero yaw)."""
        pts_world_xy = self._pts_local[0, :, :2] + table_pos[:2]
        return coohoi_assign_contact_points(
            root_xy[None], table_pos[None, :2], self._coohoi_points, pts_world_xy[None]
        )[0]

    def seed(self, seed: int) -> None:
        """Restart the reset-distribution generator (the next reset() draws from it)."""
        self.rng = np.random.default_rng(seed)

    def reset(self) -> EnvStep:
        """Reset every environment; returns the first observations (rewards zero)."""
        E = self.num_envs
        all_envs = np.arange(E)
        self._reset_envs(all_envs)
        kin, table = self._read()
        rim = self._rim_world(table)
        self.prev_root_pos = kin.root_pos.astype(np.float64)
        _, np_dist = geo.nearest_perimeter_index(kin.root_pos[..., :2].astype(np.float64), rim[..., :2])
        _, hd = geo.nearest_perimeter_index_3d(kin.hand_pos.reshape(E, -1, 3).astype(np.float64), rim)
        # after a reset the windows hold copies of the reset frame (docs/INTERFACES.md)
        self.np_window[:] = np_dist[..., None]
        if self.amp_window is not None:
            self.amp_window[:] = self._amp_frames(kin.body)[:, :, None, :]
        self._kin, self._table_state = kin, table
        return EnvStep(
            obs=self._observe(kin, table, rim),
            rewards=_zero_terms(np_dist, hd.reshape(E, self.team_size, 2)),
            task_reward=np.zeros((E, self.team_size), dtype=np.float32),
            terminated=np.zeros(E, dtype=bool),
            truncated=np.zeros(E, dtype=bool),
            done=np.zeros(E, dtype=bool),
            np_dist=np_dist.astype(np.float32),
            amp_window=None if self.amp_window is None else self.amp_window.copy(),
            np_dist_window=self.np_window.copy(),
            episode_metrics=[],
        )

    # ---- regrouping (envs.team_size_draw='per_reset', teamhoi.rl.team_size_draw) ------------------

    # Per-environment state, (E, ...) rows: what `regroup` carries over for the kept rows.
    # Everything else per environment is rebuilt there (MjData list, raw buffers, table
    # geometry, the body's batch size, the episode tracker's own rows); tests check that no
    # (E, ...) array is left out (tests/unit/test_team_size_draw.py).
    _PER_ENV_ROWS = (
        "target",
        "putdown",
        "step_count",
        "_needs_reset",
        "prev_root_pos",
        "np_window",
        "amp_window",
        "designated_idx",
        "_warning_counts",
        "_diverged_now",
        "_fell_now",
    )

    def regroup(self, keep: np.ndarray, add: int) -> EnvStep:
        """Keep the environments `keep` (in that order; their MjData, episode state and
        windows carry over untouched) and append `add` freshly reset ones (spec 3 reset,
        drawn from this env's reset generator): E becomes len(keep) + add. Returns the
        observations of every row now (as `reset()` does; rewards zero), the next inputs of
        a sampler. Used between iterations to move environments between team-size groups."""
        keep = np.asarray(keep, dtype=np.int64)
        add = int(add)
        E = len(keep) + add
        if E < 1:
            raise ValueError("CarryEnv.regroup: a group keeps at least one environment")

        def rows(a: np.ndarray) -> np.ndarray:
            return np.concatenate([a[keep], np.zeros((add,) + a.shape[1:], dtype=a.dtype)])

        for name in self._PER_ENV_ROWS:
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, rows(value))
        self.datas = [self.datas[i] for i in keep] + [mujoco.MjData(self.model) for _ in range(add)]
        self.__dict__.pop("_warn_views", None)  # views of the old list's MjData
        self.raw = RawStateBuffers(self.model, E)
        self.agents = dataclasses.replace(self.agents, num_envs=E)  # type: ignore[type-var]  # every body is a dataclass; AgentBody, their ABC, is not
        self.tracker.regroup(keep, add)
        self._table_rows(E)
        self.num_envs = E
        self.cfg = copy.copy(self.cfg)  # (its checks were done at construction; E >= 1 here)
        self.cfg.num_envs = E
        new = np.arange(len(keep), E)
        if add:
            self._reset_envs(new)
        kin, table = self._read()
        rim = self._rim_world(table)
        _, np_dist = geo.nearest_perimeter_index(kin.root_pos[..., :2].astype(np.float64), rim[..., :2])
        _, hd = geo.nearest_perimeter_index_3d(kin.hand_pos.reshape(E, -1, 3).astype(np.float64), rim)
        if add:  # a new episode's windows hold copies of its reset frame, as after reset()
            self.np_window[new] = np_dist[new][..., None]
            if self.amp_window is not None:
                self.amp_window[new] = self._amp_frames(kin.body)[new][:, :, None, :]
        self.prev_root_pos = kin.root_pos.astype(np.float64)
        self._kin, self._table_state = kin, table
        return EnvStep(
            obs=self._observe(kin, table, rim),
            rewards=_zero_terms(np_dist, hd.reshape(E, self.team_size, 2)),
            task_reward=np.zeros((E, self.team_size), dtype=np.float32),
            terminated=np.zeros(E, dtype=bool),
            truncated=np.zeros(E, dtype=bool),
            done=np.zeros(E, dtype=bool),
            np_dist=np_dist.astype(np.float32),
            amp_window=None if self.amp_window is None else self.amp_window.copy(),
            np_dist_window=self.np_window.copy(),
            episode_metrics=[],
        )

    # ---- step ---------------------------------------------------------------------------------

    def _check_step(self, actions: np.ndarray) -> np.ndarray:
        """The actions as an array, after checking that a step may be taken with them."""
        if self._kin is None:
            raise RuntimeError("call reset() before step()")
        a = self._check_actions(actions)
        if self._needs_reset.any():
            raise RuntimeError(
                f"environments {np.flatnonzero(self._needs_reset).tolist()} finished their episode and "
                "EnvConfig.auto_reset is False: call reset() before step()"
            )
        return a

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        a = np.asarray(actions)
        want = (self.num_envs, self.team_size, self.action_dim)
        if a.shape != want:
            raise ValueError(f"actions must have shape (E, n, action_dim) = {want}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("actions contain NaN or inf")
        return a

    def _apply_actions(self, actions: np.ndarray) -> None:
        """The body's controls of the actions, in the state read after the last step / reset."""
        self.agents.apply_actions(self.datas, actions, self.raw)

    def _physics(self) -> None:
        m, k, datas = self.model, self.physics.substeps, self.datas
        perf, cpu, raw, spent, spent_cpu = time.perf_counter, time.thread_time, self.raw, 0.0, 0.0
        for e, d in enumerate(datas):
            t0, c0 = perf(), cpu()
            mujoco.mj_step(m, d, nstep=k)
            spent_cpu += cpu() - c0  # only mj_step counts as physics (teamhoi bench env)
            spent += perf() - t0
            # While this MjData is still in cache: positions, com and velocities of the
            # post-step instant (after mj_step MuJoCo's xpos / cvel still describe the start of
            # the last substep), then the copy of the state the task reads (_read(raw_ready=True)).
            refresh_kinematics(m, d)
            raw.read_row(datas, e)
        self.physics_seconds += spent
        self.physics_cpu_seconds += spent_cpu
        self._check_divergence()

    def _warning_views(self) -> list[np.ndarray]:
        """Views of every MjData's warning counters (mjNWARNING,), cached: they point into the
        MjData's own memory (valid for its lifetime; dropped on pickling, see __getstate__)."""
        views = self.__dict__.get("_warn_views")
        if views is None or len(views) != len(self.datas):
            views = self._warn_views = [d.warning.number for d in self.datas]
        return views

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_warn_views", None)  # views of this process's MjData memory
        return state

    def _check_divergence(self) -> None:
        """Flag environments whose physics diverged during this step. MuJoCo then resets the
        MjData to the model's default pose itself (warnings BADQPOS / BADQVEL / BADQACC);
        such an episode is terminated and counted in `self.diverged`, never silently
        continued from the default pose."""
        counts = np.array(self._warning_views())[:, _DIVERGENCE_WARNINGS].sum(axis=1)
        self._diverged_now = counts > self._warning_counts
        self._warning_counts = counts
        if self._diverged_now.any():
            self.diverged += int(self._diverged_now.sum())
            log.warning(
                "physics diverged in environments %s (total %d); terminating those episodes",
                np.flatnonzero(self._diverged_now).tolist(),
                self.diverged,
            )

    def _terminated(self, kin: AgentKinematics, table: TableState) -> np.ndarray:
        """Spec 3: any agent fallen, or the table centre below 0.70 m / above 1.30 m; falls
        not in the first `fall_grace_steps` steps of an episode (the table test neither unless
        `grace_table_height` is false). Records which environments ended by a fall."""
        z = table.pos[:, 2]
        table_out = (z < TABLE_MIN_HEIGHT) | (z > TABLE_MAX_HEIGHT)
        past_grace = self.step_count > self.cfg.fall_grace_steps
        term = table_out & past_grace if self.cfg.grace_table_height else table_out
        self._fell_now = self.agents.fallen(self.datas, kin) & past_grace
        return term | self._fell_now | self._diverged_now

    def _table_touched(self, e: int) -> bool:
        """Some hand / forearm geom of any agent is in contact with the table (spec 10)."""
        d = self.datas[e]
        if d.ncon == 0:
            return False
        g = d.contact.geom  # (ncon, 2)
        t0, t1 = np.isin(g[:, 0], self._table_geoms), np.isin(g[:, 1], self._table_geoms)
        h0, h1 = np.isin(g[:, 0], self._touch_geoms), np.isin(g[:, 1], self._touch_geoms)
        return bool(np.any((t0 & h1) | (t1 & h0)))

    def _touching(self, terms: RewardTerms) -> np.ndarray:
        """(E,) some hand / forearm touches the table. Queried from the contacts only where
        every hand is within 0.12 m of a perimeter point: elsewhere the step cannot be
        cooperative whatever the contacts (metrics.cooperative_step), so the answer is unused."""
        out = np.zeros(self.num_envs, dtype=bool)
        for e in np.flatnonzero((terms.hand_dist < COOP_HAND_DIST).all(axis=(1, 2))):
            out[e] = self._table_touched(int(e))
        return out

    def _advance_episodes(self, table: TableState) -> None:
        """Task bookkeeping of the step: its count, and the putdown phase (spec 3: it begins,
        and stays on, once the table centre is within 0.03 m of the target)."""
        self.step_count += 1
        self.putdown |= np.linalg.norm(table.pos[:, :2] - self.target[:, :2], axis=-1) < PUTDOWN_RADIUS

    def _rewards(
        self, kin: AgentKinematics, table: TableState, rim: np.ndarray, rim_normals: np.ndarray
    ) -> RewardTerms:
        """Task reward terms of the post-step state (spec 5, the stage's weights)."""
        return compute_rewards(
            RewardInputs(
                table_kind=self._kind_code,
                table_size=self._size,
                table_pos=table.pos,
                table_quat=table.quat,
                root_pos=kin.root_pos,
                prev_root_pos=self.prev_root_pos,
                root_quat=kin.root_quat,
                hand_pos=kin.hand_pos,
                target_pos=self.target,
                putdown=self.putdown,
                dt=self.physics.control_dt,
                designated_idx=self.designated_idx if self.coohoi else None,
                perimeter=PerimeterWorld(self._pts_local, self._span, rim, rim_normals),
            ),
            self.weights,
        )

    def _track(self, table: TableState, rim: np.ndarray, terms: RewardTerms) -> None:
        """Per-episode metrics of the step (spec 10)."""
        self.tracker.update(
            table_pos=table.pos,
            target_pos=self.target,
            rim_world=rim,
            hand_dist=terms.hand_dist,
            touching=self._touching(terms),
            putdown=self.putdown,
            task_reward=terms.total,
        )

    def _finish_episodes(self, done_envs: np.ndarray) -> list[EpisodeMetrics]:
        """Metrics of the episodes that ended (with whether a fall ended them); without
        auto-reset their environments wait for reset()."""
        if not len(done_envs):
            return []
        if not self.cfg.auto_reset:
            self._needs_reset[done_envs] = True
        return [dataclasses.replace(m, fell=bool(self._fell_now[m.env_index])) for m in self.tracker.finish(done_envs)]

    def _auto_reset(self, done_envs: np.ndarray) -> tuple[AgentKinematics, TableState]:
        """Reset the finished environments; their new state (rows of `done_envs` only)."""
        self._reset_envs(done_envs)
        return self._read(done_envs)

    def _push_windows(
        self, np_dist: np.ndarray, kin: AgentKinematics, sub_kin: AgentKinematics | None
    ) -> np.ndarray | None:
        """Shift the post-step, pre-reset d_np and AMP frames into the windows (newest first).
        One AMP feature call covers the pre-reset frames of every environment and the reset
        frames of the reset ones (`sub_kin`, None when none was reset); the latter are
        returned, for `_restart_rows` (None without AMP or reset)."""
        self.np_window[:, :, 1:] = self.np_window[:, :, :-1]
        self.np_window[:, :, 0] = np_dist
        amp_reset = None
        if self.amp_window is not None:
            if sub_kin is not None:
                frames = self._amp_frames(kin.body.concat(sub_kin.body))
                frames, amp_reset = frames[: self.num_envs], frames[self.num_envs :]
            else:
                frames = self._amp_frames(kin.body)
            self.amp_window[:, :, 1:] = self.amp_window[:, :, :-1]
            self.amp_window[:, :, 0] = frames
        return amp_reset

    def _restart_rows(
        self,
        done_envs: np.ndarray,
        kin: AgentKinematics,
        table: TableState,
        sub_kin: AgentKinematics,
        sub_table: TableState,
        rim: np.ndarray,
        amp_reset: np.ndarray | None,
    ) -> np.ndarray:
        """Make the rows of the reset environments their new episode's first state (the
        returned observations, the windows after a reset); returns the rim with those rows."""
        kin.write_rows(done_envs, sub_kin)
        table.write_rows(done_envs, sub_table)
        rim = rim.copy()
        rim[done_envs] = self._rim_world(sub_table)
        _, np_new = geo.nearest_perimeter_index(sub_kin.root_pos[..., :2].astype(np.float64), rim[done_envs][..., :2])
        self.np_window[done_envs] = np_new[..., None]
        if amp_reset is not None:
            self.amp_window[done_envs] = amp_reset[:, :, None, :]
        return rim

    def step(self, actions: np.ndarray) -> EnvStep:
        a = self._check_step(actions)
        self._apply_actions(a)
        self._physics()
        kin, table = self._read(raw_ready=True)
        rim, rim_normals = self._perimeter_world(table)
        self._advance_episodes(table)
        terms = self._rewards(kin, table, rim, rim_normals)

        terminated = self._terminated(kin, table)
        truncated = (self.step_count >= self.episode_length) & ~terminated
        done = terminated | truncated
        self._track(table, rim, terms)
        done_envs = np.flatnonzero(done)
        episode_metrics = self._finish_episodes(done_envs)
        resetting = self.cfg.auto_reset and len(done_envs) > 0
        final_obs = None
        if resetting and truncated.any():
            # before the reset (which draws a new target): the truncated episodes' last
            # observation, on a shallow copy: _observe fills a lazily computed proprio in, and
            # the reset below writes rows of kin in place (the returned proprio must not alias them)
            final_obs = self._observe(dataclasses.replace(kin), table, rim)
            final_obs.proprio = final_obs.proprio.copy()
        sub_kin, sub_table = self._auto_reset(done_envs) if resetting else (None, None)

        amp_reset = self._push_windows(terms.np_dist, kin, sub_kin)
        amp_out = None if self.amp_window is None else self.amp_window.copy()
        np_window_out = self.np_window.copy()
        if resetting:
            rim = self._restart_rows(done_envs, kin, table, sub_kin, sub_table, rim, amp_reset)
        self._table_state = table
        self.prev_root_pos = kin.root_pos.astype(np.float64)
        self._kin = kin
        return EnvStep(
            obs=self._observe(kin, table, rim),
            rewards=terms,
            task_reward=terms.total,
            terminated=terminated,
            truncated=truncated,
            done=done,
            np_dist=terms.np_dist,
            amp_window=amp_out,
            np_dist_window=np_window_out,
            episode_metrics=episode_metrics,
            final_obs=final_obs,
        )

    # ---- conveniences -------------------------------------------------------------------------

    def random_actions(self, rng: np.random.Generator | None = None) -> np.ndarray:
        rng = rng or self._action_rng
        return rng.uniform(-1.0, 1.0, size=(self.num_envs, self.team_size, self.action_dim)).astype(np.float32)
