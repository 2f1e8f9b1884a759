"""`teamhoi bench mover-script`: is the carrying task physically solvable by movers? (issue 35)

A scripted team drives n movers through the whole task in the real CarryEnv (its table
physics, its reset draws, its success definition of spec 10), with mover actions as the policy
gives them (teamhoi.sim.mover: heading-frame velocity, yaw rate, hand-height target, each in
[-1, 1]). No learning: if this team cannot lift or carry a table, no policy can, and the
reason is in the body or the table, not in the training.

The script (`ScriptedTeam`), per environment, in phases the whole team passes together:

1. approach: every mover walks to its stand (`plan_stands`: n grips spread round the rim, each
   a pair of perimeter points about 0.5 m apart on one side, the mover's hand separation; the
   root 0.3 m out from the grip's midpoint, facing in), round the table outside its corners;
2. lift: once every mover stands within 3 cm and 3 degrees of its stand, the hands rise to the
   height that brings the held perimeter points to 0.94 m (spec 3's carrying height);
3. carry: once the table centre is lifted above 0.86 m (spec 10's transport-window height) or
   the lift has had LIFT_PATIENCE_STEPS, every mover moves with the velocity the table should
   have (towards the goal, slowing in the last metre) plus a correction towards its stand in
   the table's current frame;
4. put down: once the putdown phase begins (spec 3: centre within 0.03 m of the goal), the
   movers stop and lower their hands to the neutral height, then step back.

Per episode it records the phases reached, judged from the env's own quantities: `stand`
(every root within 3 cm of its stand), `contact` (every hand within 0.04 m of a perimeter
point: spec 5's contact, so r_contact and r_transport's gate), `lift` (table centre above
0.86 m), `carry` (the transport window opened: lifted and moved 0.2 m, spec 10), `success`
(spec 10, the env's EpisodeMetrics) and `set_down` (after success the table stands on its legs
again, centre below 0.85 m, with no hand in contact). It also prints the forces that decide
the lift: the table's weight and the most the team's hands push up (teamhoi.sim.mover
`hand_lift_force`), for each `--hand-gains` value (envs.mover_hand_gain). Last line per gain:
`mover script (hand gain G): SR n=2 A, n=4 B, n=8 C (normal tables); heavy n=2 D, n=4 E, n=8 F`.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np

from teamhoi import rotations as rot
from teamhoi.config import MOVER_CARRY_GRIP_HEIGHT, MOVER_CARRY_HAND_FORWARD
from teamhoi.sim import mover as mv
from teamhoi.sim.tables import load_table
from teamhoi.task.env import CarryEnv
from teamhoi.task.env_config import EnvConfig
from teamhoi.task.metrics import WINDOW_MIN_HEIGHT
from teamhoi.task.rewards import CONTACT_DIST, LIFT_HEIGHT

# ---- the plan ------------------------------------------------------------------------------------

GRIP_SPAN = 2 * mv.HAND_HALF_SEPARATION  # the mover's hands are 0.5 m apart
MAX_GRIP_SAG = 0.04  # m: the points under a grip lie this close to its chord
# each hand at most this far (xy) from its point: a hand under the top is 0.03 m below the
# point (spec 2: points 0.01 m below the bottom face; hand radius 0.04), and contact is e < 0.04
MAX_GRIP_ERROR = 0.015
ROUTE_CLEARANCE = 0.7  # m beyond the table's bounding circle: the ring the movers walk round on
APPROACH_OUT = 0.35  # m: the last leg starts this far out along the stand's normal

# ---- the controller ------------------------------------------------------------------------------

WALK_GAIN, WALK_SPEED = 3.0, 2.0  # 1/s, m/s
YAW_GAIN = 5.0  # 1/s
STAND_TOL, STAND_YAW_TOL = 0.03, np.radians(3.0)
LIFT_POINT_HEIGHT = LIFT_HEIGHT  # spec 3: the held points at 0.94 m while carrying
LIFT_START_HEIGHT = 0.76  # hand centre just under the top's bottom face (0.82 - 0.04 - 0.02)
LIFT_RATE = 0.2  # m/s
LIFT_PATIENCE_STEPS = 60  # 2 s: a table the hands cannot lift is carried (dragged) from here
CARRY_GAIN, CARRY_SPEED = 1.0, 1.0  # the table's commanded velocity: gain 1/s, at most 1 m/s
CARRY_ACCEL = 1.0  # m/s^2: a 64 kg table needs 64 N of the hands' friction for it
HOLD_GAIN = 4.0  # 1/s: each mover's pull back to its stand in the table's frame while carrying
RELEASE_STEPS = 30  # after the hands are lowered, 1 s of stepping back
SET_DOWN_HEIGHT = 0.85  # a table on its legs has its centre at 0.84 m (spec 2)

APPROACH, LIFT, CARRY, PUTDOWN = 0, 1, 2, 3
PHASES = ("stand", "contact", "lift", "carry", "success", "set_down")


@dataclass(frozen=True)
class Stand:
    """Where one mover stands in the table's frame: root xy, heading, and its grip's points."""

    root_xy: np.ndarray  # (2,)
    yaw: float
    points: tuple[int, int]  # perimeter indices under its left and right hand


def grip_chords(points_local: np.ndarray) -> list[tuple[int, int, float]]:
    """Every grip the rim offers: (k, k + m, error) for perimeter points k, k + m about GRIP_SPAN
    apart with the points between within MAX_GRIP_SAG of the chord (one side of a box, no
    corner between; a round rim's 0.5 m chord sags 0.03 m), error = |chord - GRIP_SPAN| / 2
    (each hand's distance from its point) at most MAX_GRIP_ERROR."""
    K = len(points_local)
    xy = points_local[:, :2]
    out = []
    for k in range(K):
        best = None
        for m in range(2, K // 4):
            j = (k + m) % K
            ab = xy[j] - xy[k]
            chord = float(np.linalg.norm(ab))
            between = xy[[(k + i) % K for i in range(1, m)]] - xy[k]
            sag = np.abs(between[:, 0] * ab[1] - between[:, 1] * ab[0]).max() / chord
            err = abs(chord - GRIP_SPAN) / 2
            if sag <= MAX_GRIP_SAG and (best is None or err < best[2]):
                best = (k, j, err)
        if best is not None and best[2] <= MAX_GRIP_ERROR:
            out.append(best)
    return out


def plan_stands(points_local: np.ndarray, n: int, hand_forward: float = mv.HAND_FORWARD) -> list[Stand]:
    """n stands spread round the rim: n grips (`grip_chords`) whose midpoints are as evenly
    spaced as the rim allows (the largest smallest gap between neighbours' midpoints, in
    perimeter indices, found greedily for each first grip), with a free perimeter point
    between two grips (neighbours' hands, 0.08 m across, stay apart) and roots at least 0.5 m
    apart (two movers' discs are 0.4 m across). Each root stands `hand_forward` (the body's
    EnvSettings.mover_hand_forward) out from its grip's midpoint: hands on the points."""
    K = len(points_local)
    chords = grip_chords(points_local)
    mids = np.array([(k + _span(k, j, K) / 2) % K for k, j, _ in chords])
    order = np.argsort(mids, kind="stable")
    stands = [_stand_of(points_local, k, j, hand_forward) for k, j, _ in chords]
    points = [{p % K for p in range(k, k + _span(k, j, K) + 1)} for k, j, _ in chords]
    margin = [{(k - 1) % K, (j + 1) % K} | p for (k, j, _), p in zip(chords, points)]

    def spread(gap: float) -> list[int] | None:
        for first in range(len(order)):
            chosen = [int(order[first])]
            for step in range(1, len(order)):
                c = int(order[(first + step) % len(order)])
                ahead = (mids[c] - mids[chosen[-1]]) % K
                behind = (mids[chosen[0]] - mids[c]) % K
                if (
                    ahead < gap
                    or behind < gap
                    or (mids[c] - mids[chosen[0]]) % K < (mids[chosen[-1]] - mids[chosen[0]]) % K
                ):
                    continue
                if any(margin[c] & points[o] for o in chosen) or any(
                    np.linalg.norm(stands[c].root_xy - stands[o].root_xy) < 0.5 for o in chosen
                ):
                    continue
                chosen.append(c)
                if len(chosen) == n:
                    return chosen
            if n == 1:
                return chosen
        return None

    for gap in np.arange(K / n, 0.0, -0.25):
        chosen = spread(float(gap))
        if chosen is not None:
            return [stands[c] for c in chosen]
    raise ValueError(f"plan_stands: no placement of {n} movers on this table's rim")


def _span(k: int, j: int, K: int) -> int:
    return (j - k) % K


def _wrap_index(d: float, K: int) -> float:
    return (d + K / 2) % K - K / 2


def _stand_of(points_local: np.ndarray, k: int, j: int, hand_forward: float) -> Stand:
    """The mover whose left hand is on point k and right hand on point j (k before j
    counter-clockwise: facing in, the left hand is the clockwise one)."""
    a, b = points_local[k, :2], points_local[j, :2]
    t = (b - a) / np.linalg.norm(b - a)
    inward = np.array([-t[1], t[0]])  # +90 degrees: into the table for the ccw order (spec 2)
    mid = 0.5 * (a + b)
    return Stand(root_xy=mid - hand_forward * inward, yaw=float(np.arctan2(inward[1], inward[0])), points=(k, j))


def assign_stands(root_xy: np.ndarray, centre_xy: np.ndarray, stands: list[Stand]) -> np.ndarray:
    """(n,) stand index of each agent: agents and stands both ordered by angle about the
    centre, matched with the cyclic shift of least total turning (no two paths cross)."""
    n = len(stands)
    a = np.arctan2(*(root_xy - centre_xy).T[::-1])
    s = np.array([np.arctan2(st.root_xy[1], st.root_xy[0]) for st in stands])
    ao, so = np.argsort(a), np.argsort(s)
    best, best_cost = None, np.inf
    for shift in range(n):
        cost = np.abs(rot.wrap_angle(s[np.roll(so, shift)] - a[ao])).sum()
        if cost < best_cost:
            best, best_cost = shift, cost
    out = np.empty(n, dtype=np.int64)
    out[ao] = np.roll(so, best)
    return out


class ScriptedTeam:
    """The scripted controller of one CarryEnv of movers (module docstring)."""

    def __init__(self, env: CarryEnv):
        if env.cfg.body != "mover":
            raise ValueError(f"ScriptedTeam drives movers; the env's body is {env.cfg.body!r}")
        self.env = env
        E, n = env.num_envs, env.team_size
        self.stands = plan_stands(env._pts_local[0], n, env.cfg.mover_hand_forward)
        self.stand_xy = np.stack([s.root_xy for s in self.stands])  # (n, 2) table frame
        self.stand_yaw = np.array([s.yaw for s in self.stands])
        ext = np.abs(env._pts_local[0, :, :2]).max(axis=0)
        self.ring = float(np.linalg.norm(ext)) + ROUTE_CLEARANCE
        self.slot = np.zeros((E, n), dtype=np.int64)
        self.phase = np.zeros(E, dtype=np.int64)
        self.phase_step = np.zeros(E, dtype=np.int64)
        self.v_table = np.zeros((E, 2))  # the table's commanded velocity while carrying
        self.reached = np.zeros((E, len(PHASES)), dtype=bool)

    # ---- episode bookkeeping

    def start(self, envs: np.ndarray) -> None:
        """New episodes in `envs` (after reset): assign stands, phase approach."""
        st = self.env.state
        for e in envs:
            c = st.table.pos[e, :2].astype(np.float64)
            self.slot[e] = assign_stands(st.agents.root_pos[e, :, :2].astype(np.float64), c, self.stands)
        self.phase[envs] = APPROACH
        self.phase_step[envs] = 0
        self.v_table[envs] = 0.0
        self.reached[envs] = False

    # ---- geometry in the world

    def _table_frame(self) -> tuple[np.ndarray, np.ndarray]:
        st = self.env.state
        return st.table.pos[:, :2].astype(np.float64), rot.heading_angle(st.table.quat.astype(np.float64))

    def _stands_world(self) -> tuple[np.ndarray, np.ndarray]:
        """(E, n, 2) stand roots and (E, n) headings of each agent in the world."""
        c, tyaw = self._table_frame()
        xy = self.stand_xy[self.slot]  # (E, n, 2)
        world = c[:, None] + rot.rotate_2d(xy, tyaw[:, None])
        return world, rot.wrap_angle(self.stand_yaw[self.slot] + tyaw[:, None])

    # ---- actions

    def act(self) -> np.ndarray:
        env, st = self.env, self.env.state
        E, n = env.num_envs, env.team_size
        root = st.agents.root_pos[..., :2].astype(np.float64)
        yaw = rot.heading_angle(st.agents.root_quat.astype(np.float64))
        goal_xy, goal_yaw = self._stands_world()
        c, _ = self._table_frame()
        err = goal_xy - root
        yaw_err = rot.wrap_angle(goal_yaw - yaw)
        at_stand = (np.linalg.norm(err, axis=-1) < STAND_TOL) & (np.abs(yaw_err) < STAND_YAW_TOL)
        hands = st.agents.hand_pos.astype(np.float64)
        hand_dist = np.linalg.norm(
            hands[:, :, :, None, :] - st.rim[:, None, None, :, :].astype(np.float64), axis=-1
        ).min(axis=-1)  # (E, n, 2)
        z = st.table.pos[:, 2]

        # the phase record (what was reached at this state)
        self.reached[:, 0] |= at_stand.all(axis=1)
        self.reached[:, 1] |= (hand_dist < CONTACT_DIST).all(axis=(1, 2))
        self.reached[:, 2] |= z > WINDOW_MIN_HEIGHT
        moved = np.linalg.norm(st.table.pos[:, :2] - 0.0, axis=-1) > 0.2  # reset at the origin
        self.reached[:, 3] |= self.reached[:, 2] & moved & (z > WINDOW_MIN_HEIGHT)
        self.reached[:, 4] |= env.putdown
        self.reached[:, 5] |= env.putdown & (z < SET_DOWN_HEIGHT) & (hand_dist >= CONTACT_DIST).all(axis=(1, 2))

        # phase transitions
        self.phase_step += 1
        nxt = self.phase.copy()
        nxt[(self.phase == APPROACH) & at_stand.all(axis=1)] = LIFT
        lifted = z > WINDOW_MIN_HEIGHT + 0.05
        nxt[(self.phase == LIFT) & (lifted | (self.phase_step > LIFT_PATIENCE_STEPS))] = CARRY
        nxt[env.putdown & (self.phase != PUTDOWN)] = PUTDOWN
        self.phase_step[nxt != self.phase] = 0
        self.phase = nxt

        v = np.zeros((E, n, 2))
        hand_h = np.full((E, n), mv.HAND_HEIGHT_DEFAULT)
        lift_h = LIFT_POINT_HEIGHT - 0.03  # hand centre 0.04 below the top's bottom face (0.01 below the point)
        # approach: route round the table, then in along the stand's normal
        a = self.phase == APPROACH
        if a.any():
            v[a] = self._route(root[a], c[a], goal_xy[a], goal_yaw[a])
        lift = self.phase == LIFT
        # the hands rise together at LIFT_RATE from just under the top: a team near its force
        # limit that lifts at the servo's full rate lifts one side first and tips the table
        ramp = LIFT_START_HEIGHT + LIFT_RATE * self.phase_step * env.physics.control_dt
        hand_h[lift] = np.minimum(lift_h, ramp[lift])[:, None]
        v[lift] = _clip_norm(WALK_GAIN * err[lift], WALK_SPEED)
        carry = self.phase == CARRY
        if carry.any():
            to_goal = env.target[carry, :2] - c[carry]
            v_table = _clip_norm(CARRY_GAIN * to_goal, CARRY_SPEED)
            # at most CARRY_ACCEL: the hands hold the table by friction alone (spec 1's 1.0 x its
            # weight share), a faster start slides it off them
            dv = _clip_norm(v_table - self.v_table[carry], CARRY_ACCEL * self.env.physics.control_dt)
            v_table = self.v_table[carry] = self.v_table[carry] + dv
            # the team's mean velocity is the table's command; the hold term only keeps the
            # formation's shape (its mean removed: movers pressing on the table and each other
            # leave stand errors whose mean would otherwise stall the table short of the goal)
            hold = err[carry] - err[carry].mean(axis=1, keepdims=True)
            v[carry] = v_table[:, None] + _clip_norm(HOLD_GAIN * hold, WALK_SPEED)
            hand_h[carry] = lift_h
        put = self.phase == PUTDOWN
        if put.any():
            back = self.phase_step[put] > RELEASE_STEPS  # hands down first, then step back
            out = -np.stack([np.cos(yaw[put]), np.sin(yaw[put])], axis=-1)
            v[put] = np.where(back[:, None, None], 0.5 * out, _clip_norm(HOLD_GAIN * err[put], 0.3))
            hand_h[put] = mv.HAND_HEIGHT_DEFAULT - 0.1
        actions = np.zeros((E, n, 4))
        local = rot.rotate_2d(v, -yaw)
        actions[..., :2] = local / mv.MAX_SPEED
        actions[..., 2] = YAW_GAIN * yaw_err / mv.MAX_YAW_RATE
        actions[..., 3] = (hand_h - mv.HAND_HEIGHT_DEFAULT) / mv.HAND_HEIGHT_RANGE
        return np.clip(actions, -1.0, 1.0).astype(np.float32)

    def _route(self, root: np.ndarray, c: np.ndarray, goal: np.ndarray, goal_yaw: np.ndarray) -> np.ndarray:
        """(k, n, 2) walking velocity: to the stand's approach point on the stand's normal
        (APPROACH_OUT further out), round the ring when the straight way would cross the
        table, then the last leg in."""
        inward = np.stack([np.cos(goal_yaw), np.sin(goal_yaw)], axis=-1)
        pre = goal - APPROACH_OUT * inward
        rel, rel_pre = root - c[:, None], pre - c[:, None]
        ang, ang_pre = np.arctan2(rel[..., 1], rel[..., 0]), np.arctan2(rel_pre[..., 1], rel_pre[..., 0])
        dang = rot.wrap_angle(ang_pre - ang)
        r = np.linalg.norm(rel, axis=-1)
        # far round: a waypoint on the ring at most 0.6 rad further round
        step = ang + np.clip(dang, -0.6, 0.6)
        ring_pt = c[:, None] + self.ring * np.stack([np.cos(step), np.sin(step)], axis=-1)
        on_the_way = np.abs(dang) < 0.35
        close = np.linalg.norm(root - pre, axis=-1) < 0.1
        near_line = np.linalg.norm(root - pre, axis=-1) < APPROACH_OUT + 0.15
        target = np.where(on_the_way[..., None] | (r < self.ring * 0.9)[..., None], pre, ring_pt)
        target = np.where((close | near_line)[..., None] & on_the_way[..., None], goal, target)
        return _clip_norm(WALK_GAIN * (target - root), WALK_SPEED)


def _clip_norm(v: np.ndarray, vmax: float) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v * np.minimum(1.0, vmax / np.maximum(norm, 1e-9))


# ---- episodes --------------------------------------------------------------------------------------


@dataclass
class ScriptResult:
    team_size: int
    table: str
    episodes: int
    reached: np.ndarray  # (episodes, len(PHASES)) bool
    success: np.ndarray  # (episodes,) the env's EpisodeMetrics.success
    steps: np.ndarray  # (episodes,) episode lengths
    cpu_s: float

    def rate(self, phase: str) -> float:
        return float(self.reached[:, PHASES.index(phase)].mean())

    @property
    def sr(self) -> float:
        return float(self.success.mean())


def run_script(
    team_size: int,
    table: str,
    episodes: int,
    seed: int = 0,
    episode_length: int = 600,
    num_envs: int | None = None,
    action_noise_std: float = 0.0,
    **env_overrides,
) -> ScriptResult:
    """`episodes` scripted episodes of `team_size` movers with `table` in CarryEnv (stage
    finetune: every reward term; spec 10 success from the env's own metrics).

    `action_noise_std` > 0 adds Gaussian noise of that std to every action dimension, un-clipped,
    as a policy's sampling does (a = mean + exp(log_std) eps, teamhoi.nn.actor_critic): how much
    of the task a team that knows it still does under a given exploration noise."""
    E = int(num_envs or episodes)
    cfg = EnvConfig(
        body="mover",
        stage="finetune",
        team_size=team_size,
        table=table,
        num_envs=E,
        seed=seed,
        episode_length=episode_length,
        **env_overrides,
    )
    env = CarryEnv(cfg)
    team = ScriptedTeam(env)
    noise = np.random.default_rng(seed + 7919)
    t0 = time.process_time()
    reached: list[np.ndarray] = []
    success: list[bool] = []
    steps: list[int] = []
    env.reset()
    team.start(np.arange(E))
    while len(success) < episodes:
        actions = team.act()
        if action_noise_std > 0:
            actions = actions + action_noise_std * noise.standard_normal(actions.shape)
        out = env.step(actions)
        done = np.array([m.env_index for m in out.episode_metrics], dtype=np.int64)
        for m in out.episode_metrics:
            if len(success) < episodes:
                reached.append(team.reached[m.env_index].copy())
                success.append(m.success)
                steps.append(m.length)
        if len(done):
            team.start(done)
    return ScriptResult(
        team_size, table, episodes, np.array(reached), np.array(success), np.array(steps), time.process_time() - t0
    )


# ---- the benchmark ---------------------------------------------------------------------------------

DEFAULT_SIZES = (2, 4, 8)
DEFAULT_TABLES = ("square", "rectangle", "round", "heavy_square", "heavy_rectangle", "heavy_round")


def table_weight(table: str) -> float:
    """N: the table's weight (top and four legs, spec 2)."""
    t = load_table(table)
    return (t.top_mass + 4 * t.leg_mass) * 9.81


def _csv(text: str, cast, what: str, allowed: str) -> list:
    try:
        vals = [cast(x) for x in text.split(",") if x.strip()]
    except ValueError:
        vals = []
    if not vals:
        raise SystemExit(
            f"teamhoi bench mover-script: {what} must be a comma-separated list of {allowed}; got {text!r}"
        )
    return vals


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default=",".join(map(str, DEFAULT_SIZES)), metavar="N,..", help="team sizes")
    parser.add_argument("--tables", default=",".join(DEFAULT_TABLES), metavar="T,..", help="tables (assets/tables)")
    parser.add_argument(
        "--hand-gains",
        default="1",
        metavar="G,..",
        help="envs.mover_hand_gain values to run the grid with (default 1, the body as it is; e.g. 1,2)",
    )
    parser.add_argument(
        "--action-noise",
        default="0",
        metavar="S,..",
        help="std of Gaussian noise added to every action (a policy's exp(network.log_std)) to run the grid with "
        "(default 0; e.g. 0,0.135,0.2,0.37: the carry stages' stds)",
    )
    parser.add_argument(
        "--carry-body",
        action="store_true",
        help="the body of the carry presets (teamhoi.config MOVER_CARRY_HAND_FORWARD and _GRIP_HEIGHT; the hand "
        "gain stays --hand-gains') instead of the body as built",
    )
    parser.add_argument("--episodes", type=int, default=8, help="episodes per (team size, table) cell")
    parser.add_argument("--episode-length", type=int, default=600, help="control steps per episode (spec 10: 600)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the env's reset draws")


def run(args: argparse.Namespace) -> int:
    sizes = _csv(args.sizes, int, "--sizes", "team sizes 1..16")
    tables = _csv(args.tables, str, "--tables", "table names")
    gains = _csv(args.hand_gains, float, "--hand-gains", "positive numbers")
    noises = _csv(args.action_noise, float, "--action-noise", "numbers >= 0")
    if any(not np.isfinite(x) or x < 0 for x in noises):
        raise SystemExit(f"teamhoi bench mover-script: --action-noise must be numbers >= 0; got {args.action_noise!r}")
    body: dict[str, float] = {}
    if args.carry_body:
        body = {"mover_hand_forward": MOVER_CARRY_HAND_FORWARD, "mover_grip_height": MOVER_CARRY_GRIP_HEIGHT}
    if args.episodes < 1:
        raise SystemExit(f"teamhoi bench mover-script: --episodes must be >= 1, got {args.episodes}")
    print(
        f"scripted movers, {args.episodes} episodes per cell of {args.episode_length} steps, seed {args.seed}, "
        f"body {'of the carry presets ' + str(body) if body else 'as built'}"
    )
    head = (
        f"{'gain':>4} {'noise':>5} {'table':<16} {'n':>2} {'weight N':>8} {'lift N':>7}  "
        + " ".join(f"{p:>8}" for p in PHASES)
        + "  cpu s"
    )
    print(head)
    results: dict[tuple[float, float, str, int], ScriptResult] = {}
    for gain in gains:
        for noise in noises:
            for table in tables:
                for n in sizes:
                    r = run_script(
                        n,
                        table,
                        args.episodes,
                        seed=args.seed,
                        episode_length=args.episode_length,
                        action_noise_std=noise,
                        mover_hand_gain=gain,
                        **body,
                    )
                    results[gain, noise, table, n] = r
                    rates = " ".join(f"{r.rate(p):8.2f}" for p in PHASES)
                    lift = n * mv.hand_lift_force(gain)
                    print(
                        f"{gain:4.3g} {noise:5.3g} {table:<16} {n:>2} {table_weight(table):8.0f} {lift:7.0f}  "
                        f"{rates}  {r.cpu_s:5.1f}",
                        flush=True,
                    )

    def pooled(gain: float, noise: float, n: int, tabs: list[str]) -> str:
        rs = [results[gain, noise, t, n] for t in tabs if (gain, noise, t, n) in results]
        return f"{np.mean(np.concatenate([r.success for r in rs])):.2f}" if rs else "-"

    normal = [t for t in tables if not t.startswith("heavy")]
    heavy = [t for t in tables if t.startswith("heavy")]
    for gain in gains:
        for noise in noises:
            print(
                f"mover script (hand gain {gain:g}"
                + (f", action noise {noise:g}" if noise else "")
                + "): SR "
                + ", ".join(f"n={n} {pooled(gain, noise, n, normal)}" for n in sizes)
                + " (normal tables); heavy "
                + ", ".join(f"n={n} {pooled(gain, noise, n, heavy)}" for n in sizes)
            )
    return 0
