"""Task rewards of the carrying task (spec 5), pure and vectorised over E scenes x n agents.

Every term of spec 5 is its own small function of already-derived quantities (distances,
normals, headings), so each can be tested against a hand-worked case. `compute_rewards`
derives those quantities once (`derive_scene`), evaluates the terms whose weight is non-zero,
applies the locking / holding rules and forms the raw weighted sum (spec 5 "Total").

Conventions: arrays are float64 inside; `RewardTerms` holds float32 (E, n) arrays. Hand 0
is the LEFT hand, hand 1 the RIGHT (docs/INTERFACES.md). A term whose weight is zero is not
computed at all (spec 5) and is reported as zeros in `RewardTerms`; `RewardTerms.computed`
names the terms that were evaluated.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from teamhoi import rotations as rot
from teamhoi.constants import REWARD_TERMS
from teamhoi.task import geometry as geo
from teamhoi.task.coverage import (
    CoverageFrame,
    coverage_from_hits,
    coverage_ray_hits,
    default_coverage_frame,
)

# ---- constants of spec 5 ---------------------------------------------------------------------
STAND_GAP = 0.3  # r_pos: standing gap between root and its nearest perimeter point (m)
POS_SCALE = 2.0  # r_pos = exp(-2 (d - 0.3)^2)
NEAR_SQ_ERR = 0.04  # near condition: (d_np - 0.3)^2 <= 0.04 (|d_np - 0.3| <= 0.2 m)
VEL_MIN, VEL_MAX = 1.5, 2.5  # r_vel: preferred approach speed band along the normal (m/s)
VEL_SCALE = 2.0
FACE_SWITCH_DIST = 1.0  # r_face blends normal-facing (near) and centre-facing (far) at 1 m
FACE_SWITCH_SHARPNESS = 10.0
ANG_SCALE = 3.0  # r_ang = exp(-3 * 0.5 * (...))
FORM_COV_WEIGHT = 0.75  # r_form = 0.75 r_cov + 0.25 r_ang (paper eq. 7)
HAND_NEAR_DIST = 1.0  # r_hand is zero when d_np > 1 m
HAND_PROX_SCALE = 5.0
HAND_UP_SCALE = 3.0
HAND_SEP_MIN, HAND_SEP_MAX, HAND_SEP_SCALE = 0.4, 0.6, 5.0
HAND_SAME_HEIGHT_SCALE = 20.0
CONTACT_SOFT_DIST = 0.06  # r_contact = min_k max(0, 1 - e_k / 0.06)
CONTACT_DIST = 0.04  # a hand is in contact when e_k < 0.04
LIFT_HEIGHT = 0.94  # target height of the held points while carrying (spec 3)
LIFT_SCALE = 5.0
TRANSPORT_SCALE = 0.15
ALIGN_DONE_DIST = 0.5  # r_al = 1 when the table centre is within 0.5 m of the target
PUTDOWN_HAND_HEIGHT = 0.65
PUTDOWN_HAND_SCALE = 5.0
PUTDOWN_RELEASE_DIST = 0.07  # hand-height term is 1 once no hand is within 0.07 m
PUTDOWN_VEL_SCALE = 2.0
PUTDOWN_HEIGHT_WEIGHT, PUTDOWN_VEL_WEIGHT = 0.8, 0.2

TERM_NAMES: tuple[str, ...] = (
    "r_pos",
    "r_vel",
    "r_face",
    "r_ang",
    "r_cov",
    "r_form",
    "r_hand",
    "r_contact",
    "r_lift",
    "r_transport",
    "r_align",
    "r_putdown",
    "r_approach",
)


# ---- weights ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RewardWeights:
    """The ten weights of the total task reward (spec 5 "Total"), in the spec's order.

    total = pos r_pos + vel r_vel + face_ang sqrt(r_face r_ang) + form r_form
            + hand (r_hand r_cov) + contact r_contact + lift (r_lift r_cov)
            + transport r_tr + align r_al + putdown r_put
    """

    pos: float = 0.2
    vel: float = 0.4
    face_ang: float = 0.2
    form: float = 0.6
    hand: float = 0.7
    contact: float = 0.7
    lift: float = 0.7
    transport: float = 1.0
    align: float = 0.4
    putdown: float = 1.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"RewardWeights.{f.name} must be a finite number >= 0, got {v!r}")

    @classmethod
    def stage1(cls) -> RewardWeights:
        """Stage 1 (spec 9): transport, alignment and putdown off."""
        return cls(transport=0.0, align=0.0, putdown=0.0)

    @classmethod
    def stage2(cls) -> RewardWeights:
        """Stage 1+2 (spec 9): all ten terms."""
        return cls()

    @classmethod
    def finetune(cls) -> RewardWeights:
        """Fine-tune (spec 9): the same weights as stage 1+2."""
        return cls()

    @classmethod
    def for_stage(cls, stage: str) -> RewardWeights:
        table = {"stage1": cls.stage1, "stage2": cls.stage2, "finetune": cls.finetune}
        if stage not in table:
            raise ValueError(f"stage must be one of {sorted(table)}, got {stage!r}")
        return table[stage]()

    @classmethod
    def for_config(cls, stage: str, overrides: dict[str, float] | None = None) -> RewardWeights:
        """The stage's weights with the terms named in `overrides` (`envs.reward_weights`)
        replaced; ValueError naming the allowed terms for an unknown name."""
        overrides = dict(overrides or {})
        unknown = sorted(set(overrides) - set(REWARD_TERMS))
        if unknown:
            raise ValueError(f"unknown reward term(s) {unknown}; allowed: {', '.join(REWARD_TERMS)}")
        return dataclasses.replace(cls.for_stage(stage), **overrides)

    def as_array(self) -> np.ndarray:
        return np.array([getattr(self, f.name) for f in dataclasses.fields(self)])

    @property
    def total(self) -> float:
        """sum(w): r_task / sum(w) is only logged (spec 5)."""
        return float(self.as_array().sum())


# ---- inputs and outputs -------------------------------------------------------------------------


@dataclass
class PerimeterWorld:
    """The perimeter points of E tables (spec 2) for one step, when the caller has them already
    (the environment transforms them once per step for the observations too)."""

    points_local: np.ndarray  # (E, K, 3) in the table frame
    span: np.ndarray  # (E, 2)
    rim_world: np.ndarray  # (E, K, 3) float64, moved by the table's full pose
    normals_world: np.ndarray  # (E, K, 2) float64, rotated by the table's yaw


@dataclass
class RewardInputs:
    """One control step of E scenes with n agents each (the conformance `in_*` arrays)."""

    table_kind: np.ndarray  # (E,) 0 = box, 1 = round
    table_size: np.ndarray  # (E, 2) full width, depth of the top (round: 2R, 2R)
    table_pos: np.ndarray  # (E, 3) centre of the top
    table_quat: np.ndarray  # (E, 4) (x, y, z, w)
    root_pos: np.ndarray  # (E, n, 3)
    prev_root_pos: np.ndarray  # (E, n, 3) root one control step before
    root_quat: np.ndarray  # (E, n, 4)
    hand_pos: np.ndarray  # (E, n, 2, 3) hand 0 = LEFT, hand 1 = RIGHT
    target_pos: np.ndarray  # (E, 3) goal of the table centre
    putdown: np.ndarray  # (E,) bool: the putdown phase has begun
    dt: float  # control step (s)
    # Coverage axes / extents per scene (spec 13); None = the table's own axes and span.
    coverage_frame: CoverageFrame | None = None
    # CooHOI* baseline (spec 11): (E, n) perimeter index designated to each agent
    # (`coohoi_assign_contact_points`); None = the TeamHOI rewards of spec 5. See
    # `compute_rewards` for how the CooHOI* total differs.
    designated_idx: np.ndarray | None = None
    # Optional precomputed perimeter (from geometry.perimeter_points / perimeter_to_world for
    # THIS table kind, size and pose); None = derived here from the fields above.
    perimeter: PerimeterWorld | None = None

    def __post_init__(self) -> None:
        self.validate()

    @property
    def num_envs(self) -> int:
        return int(self.root_pos.shape[0])

    @property
    def team_size(self) -> int:
        return int(self.root_pos.shape[1])

    def validate(self) -> None:
        if self.root_pos.ndim != 3 or self.root_pos.shape[-1] != 3:
            raise ValueError(f"RewardInputs.root_pos must be (E, n, 3), got {self.root_pos.shape}")
        e, n = self.root_pos.shape[:2]
        if n < 1:
            raise ValueError("RewardInputs.root_pos: team size n must be >= 1")
        expected = {
            "table_kind": (e,),
            "table_size": (e, 2),
            "table_pos": (e, 3),
            "table_quat": (e, 4),
            "prev_root_pos": (e, n, 3),
            "root_quat": (e, n, 4),
            "hand_pos": (e, n, 2, 3),
            "target_pos": (e, 3),
            "putdown": (e,),
        }
        for name, shape in expected.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise ValueError(f"RewardInputs.{name} must have shape {shape} (E={e}, n={n}), got {got}")
        if not float(self.dt) > 0:
            raise ValueError(f"RewardInputs.dt must be > 0, got {self.dt!r}")
        if self.perimeter is not None:
            k = geo.NUM_PERIMETER_POINTS
            want = {"points_local": (e, k, 3), "span": (e, 2), "rim_world": (e, k, 3), "normals_world": (e, k, 2)}
            for name, shape in want.items():
                got = np.shape(getattr(self.perimeter, name))
                if got != shape:
                    raise ValueError(f"RewardInputs.perimeter.{name} must have shape {shape}, got {got}")
        if self.designated_idx is not None:
            idx = np.asarray(self.designated_idx)
            if idx.shape != (e, n) or not np.issubdtype(idx.dtype, np.integer):
                raise ValueError(
                    f"RewardInputs.designated_idx must be None or an integer array of shape {(e, n)}, "
                    f"got {idx.dtype} {idx.shape}"
                )
            if idx.size and (idx.min() < 0 or idx.max() >= geo.NUM_PERIMETER_POINTS):
                raise ValueError(
                    f"RewardInputs.designated_idx must index the {geo.NUM_PERIMETER_POINTS} perimeter "
                    f"points (0..{geo.NUM_PERIMETER_POINTS - 1}), got {idx.min()}..{idx.max()}"
                )

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray]) -> RewardInputs:
        """Build from the conformance file layout (`in_table_kind`, ..., `in_dt`)."""
        names = [
            "table_kind",
            "table_size",
            "table_pos",
            "table_quat",
            "root_pos",
            "prev_root_pos",
            "root_quat",
            "hand_pos",
            "target_pos",
            "putdown",
        ]
        missing = [f"in_{k}" for k in names + ["dt"] if f"in_{k}" not in data]
        if missing:
            raise KeyError(f"reward inputs missing arrays: {missing}")
        kw = {k: np.asarray(data[f"in_{k}"]) for k in names}
        kw["putdown"] = kw["putdown"].astype(bool)
        return cls(**kw, dt=float(np.asarray(data["in_dt"])))


@dataclass
class RewardTerms:
    """Reward terms of one step, (E, n) float32 each (spec 5; logged as `reward/<name>`)."""

    r_pos: np.ndarray
    r_vel: np.ndarray
    r_face: np.ndarray
    r_ang: np.ndarray
    r_cov: np.ndarray  # shared, repeated per agent
    r_form: np.ndarray
    r_hand: np.ndarray
    r_contact: np.ndarray
    r_lift: np.ndarray
    r_transport: np.ndarray  # shared
    r_align: np.ndarray  # shared
    r_putdown: np.ndarray
    r_approach: np.ndarray  # CooHOI* approach-angle reward (spec 11); zeros for TeamHOI
    total: np.ndarray  # raw weighted sum (not divided by sum(w))
    np_dist: np.ndarray  # (E, n) xy distance root -> nearest perimeter point
    hand_dist: np.ndarray  # (E, n, 2) 3D distance hand -> its nearest perimeter point
    hand_contact: np.ndarray  # (E, n, 2) 1.0 where hand_dist < 0.04
    computed: tuple[str, ...] = field(default=TERM_NAMES)  # terms actually evaluated

    def as_dict(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "computed"}


# ---- derived scene quantities -----------------------------------------------------------------


@dataclass
class SceneGeometry:
    """Quantities of spec 5's preamble, derived once per step (float64)."""

    rim_world: np.ndarray  # (E, K, 3) perimeter points P_k
    normals_world: np.ndarray  # (E, K, 2) inward normals N_k
    points_local: np.ndarray  # (E, K, 3) perimeter points in the table frame
    span: np.ndarray  # (E, 2)
    root_xy: np.ndarray  # (E, n, 2)  p
    centre_xy: np.ndarray  # (E, 2)  c
    near_idx: np.ndarray  # (E, n) index of the nearest perimeter point (xy)
    np_dist: np.ndarray  # (E, n) d_np
    near_normal: np.ndarray  # (E, n, 2) N_nearest
    velocity: np.ndarray  # (E, n, 2) v (finite difference over one control step, xy)
    heading: np.ndarray  # (E, n, 2) f
    hand_pos: np.ndarray  # (E, n, 2, 3) H_L, H_R
    hand_near_point: np.ndarray  # (E, n, 2, 3) h_k (nearest perimeter point by 3D distance)
    hand_dist: np.ndarray  # (E, n, 2) e_k
    hand_contact: np.ndarray  # (E, n, 2) bool, e_k < 0.04
    team_carrying: np.ndarray  # (E,) every agent has both hands in contact


def derive_scene(inp: RewardInputs) -> SceneGeometry:
    """Compute the spec 5 preamble quantities (nearest points, normals, velocities, ...)."""
    f64 = geo.as_f64
    e, n = inp.num_envs, inp.team_size
    table_pos = f64(inp.table_pos)
    if inp.perimeter is not None:  # the caller transformed the points already this step
        p = inp.perimeter
        pts_local, span, rim, nrm = p.points_local, p.span, f64(p.rim_world), f64(p.normals_world)
    else:
        pts_local, nrm_local, span = geo.perimeter_points_batch(inp.table_kind, inp.table_size)
        rim, nrm = geo.perimeter_to_world(pts_local, nrm_local, table_pos, f64(inp.table_quat))
    root = f64(inp.root_pos)
    root_xy = root[..., :2]
    near_idx, np_dist = geo.nearest_perimeter_index(root_xy, rim[..., :2])
    near_normal = geo.gather_points(nrm, near_idx)
    velocity = (root_xy - f64(inp.prev_root_pos)[..., :2]) / float(inp.dt)
    heading = rot.heading_direction(f64(inp.root_quat))
    hands = f64(inp.hand_pos)
    hidx, hdist = geo.nearest_perimeter_index_3d(hands.reshape(e, n * 2, 3), rim)
    hand_near = geo.gather_points(rim, hidx).reshape(e, n, 2, 3)
    hand_dist = hdist.reshape(e, n, 2)
    contact = hand_dist < CONTACT_DIST
    return SceneGeometry(
        rim_world=rim,
        normals_world=nrm,
        points_local=pts_local,
        span=span,
        root_xy=root_xy,
        centre_xy=table_pos[:, :2],
        near_idx=near_idx,
        np_dist=np_dist,
        near_normal=near_normal,
        velocity=velocity,
        heading=heading,
        hand_pos=hands,
        hand_near_point=hand_near,
        hand_dist=hand_dist,
        hand_contact=contact,
        team_carrying=contact.all(axis=(1, 2)),
    )


def _unit(v: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0)


# ---- walking terms ------------------------------------------------------------------------------


def near_condition(np_dist: np.ndarray) -> np.ndarray:
    """Spec 5: the agent stands at its spot when (d_np - 0.3)^2 <= 0.04."""
    return (np_dist - STAND_GAP) ** 2 <= NEAR_SQ_ERR


def r_pos(np_dist: np.ndarray) -> np.ndarray:
    """Walk position: exp(-2 (d_np - 0.3)^2), 1 under the near condition (spec 5)."""
    r = np.exp(-POS_SCALE * (np_dist - STAND_GAP) ** 2)
    return np.where(near_condition(np_dist), 1.0, r)


def r_vel(velocity: np.ndarray, near_normal: np.ndarray, np_dist: np.ndarray) -> np.ndarray:
    """Walk velocity towards the table along the nearest point's inward normal (spec 5).

    s = v . N; err = relu(1.5 - s) + relu(s - 2.5); exp(-2 err^2); 0 when s <= 0 (walking
    away); 1 under r_pos's near condition (no need to move once there).
    """
    s = np.einsum("...c,...c->...", velocity, near_normal)
    err = _relu(VEL_MIN - s) + _relu(s - VEL_MAX)
    r = np.where(s <= 0.0, 0.0, np.exp(-VEL_SCALE * err**2))
    return np.where(near_condition(np_dist), 1.0, r)


def r_face(
    heading: np.ndarray, near_normal: np.ndarray, root_xy: np.ndarray, centre_xy: np.ndarray, np_dist: np.ndarray
) -> np.ndarray:
    """Facing (spec 5): face the rim's inward normal when near, the table centre when far.

    r_f1 = max(0, f . N), r_f2 = max(0, f . unit(c - p)), w = sigmoid(10 (d_np - 1)),
    r_face = (1 - w) r_f1 + w r_f2.
    """
    f1 = _relu(np.einsum("...c,...c->...", heading, near_normal))
    to_centre = _unit(centre_xy[:, None, :] - root_xy)
    f2 = _relu(np.einsum("...c,...c->...", heading, to_centre))
    w = 1.0 / (1.0 + np.exp(-FACE_SWITCH_SHARPNESS * (np_dist - FACE_SWITCH_DIST)))
    return (1.0 - w) * f1 + w * f2


# ---- formation terms --------------------------------------------------------------------------


def angular_gaps(root_xy: np.ndarray, centre_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angular gaps about the table centre to the nearest counter-clockwise (g+) and clockwise
    (g-) teammate, (E, n) each, in [0, 2 pi). Requires n >= 2."""
    rel = root_xy - centre_xy[:, None, :]
    theta = np.arctan2(rel[..., 1], rel[..., 0])  # (E, n)
    ccw = np.mod(theta[:, None, :] - theta[:, :, None], 2 * np.pi)  # [e, i, j]: i -> j ccw
    cw = np.mod(theta[:, :, None] - theta[:, None, :], 2 * np.pi)
    n = theta.shape[1]
    self_mask = np.eye(n, dtype=bool)[None]
    g_plus = np.where(self_mask, np.inf, ccw).min(axis=-1)
    g_minus = np.where(self_mask, np.inf, cw).min(axis=-1)
    return g_plus, g_minus


def r_ang(root_xy: np.ndarray, centre_xy: np.ndarray) -> np.ndarray:
    """Angular spread (spec 5): exp(-3 * 0.5 ((g+ - 2pi/n)^2 + (g- - 2pi/n)^2)); 1 for n = 1."""
    e, n = root_xy.shape[:2]
    if n == 1:
        return np.ones((e, 1))
    g_plus, g_minus = angular_gaps(root_xy, centre_xy)
    return np.exp(-ANG_SCALE * _gap_error(g_plus, g_minus, n))


def _gap_error(g_plus: np.ndarray, g_minus: np.ndarray, n: int) -> np.ndarray:
    """0.5 ((g+ - 2pi/n)^2 + (g- - 2pi/n)^2): r_ang's exponent."""
    ideal = 2 * np.pi / n
    return 0.5 * ((g_plus - ideal) ** 2 + (g_minus - ideal) ** 2)


COVERAGE_INDEX_OFFSET = 2  # each projected index i is replaced by i - 2 and i + 2 (spec 5)


def coverage_candidates(near_idx: np.ndarray, points_local: np.ndarray) -> np.ndarray:
    """The 2n hull candidates of spec 5 in the table frame: points i-2 and i+2 (mod K) of each
    agent's nearest perimeter index i. Returns (E, 2n, 2)."""
    k = points_local.shape[1]
    idx = np.concatenate([(near_idx - COVERAGE_INDEX_OFFSET) % k, (near_idx + COVERAGE_INDEX_OFFSET) % k], axis=1)
    return geo.gather_points(points_local[..., :2], idx)


def r_cov(near_idx: np.ndarray, points_local: np.ndarray, frame: CoverageFrame) -> np.ndarray:
    """Principal-axes coverage (spec 5, shared): (E,) in [0, 1]; 1 for n = 1.

    The exact convex hull of the candidates (`coverage_candidates`) is probed by rays from the
    centre of mass along +-u1, +-u2 (`coverage_ray_hits`); each hit distance over the extent on
    that side gives a ratio, each axis keeps its worse side, r_cov is the mean of the axes.
    """
    e, n = near_idx.shape
    if n == 1:
        return np.ones(e)
    hits = coverage_ray_hits(coverage_candidates(near_idx, points_local), frame)
    return coverage_from_hits(hits, frame)


def r_form(r_cov_shared: np.ndarray, r_ang_agent: np.ndarray) -> np.ndarray:
    """Formation (spec 5, paper eq. 7): 0.75 r_cov + 0.25 r_ang, (E, n)."""
    return FORM_COV_WEIGHT * r_cov_shared[:, None] + (1.0 - FORM_COV_WEIGHT) * r_ang_agent


# ---- hand and contact terms ---------------------------------------------------------------------


def r_hand(hand_pos: np.ndarray, hand_near_point: np.ndarray, hand_dist: np.ndarray, np_dist: np.ndarray) -> np.ndarray:
    """Hand preparation (spec 5): both hands close to the rim, from above, 0.4-0.6 m apart,
    level; zero when the agent is farther than 1 m from the rim.

    prox = mean_k exp(-5 e_k); z_k = 1 if cos <= 0 else exp(-3 cos) with cos the z component of
    unit(H_k - h_k); r_sep = exp(-5 (relu(0.4 - s) + relu(s - 0.6))^2) with s the xy hand
    separation; r_same = exp(-20 (H_L.z - H_R.z)^2); r_hand = prox z_above r_sep r_same.
    """
    prox = np.exp(-HAND_PROX_SCALE * hand_dist).mean(axis=-1)
    cos = _unit(hand_pos - hand_near_point)[..., 2]
    z_above = np.where(cos <= 0.0, 1.0, np.exp(-HAND_UP_SCALE * cos)).mean(axis=-1)
    sep = np.linalg.norm(hand_pos[..., 0, :2] - hand_pos[..., 1, :2], axis=-1)
    r_sep = np.exp(-HAND_SEP_SCALE * (_relu(HAND_SEP_MIN - sep) + _relu(sep - HAND_SEP_MAX)) ** 2)
    r_same = np.exp(-HAND_SAME_HEIGHT_SCALE * (hand_pos[..., 0, 2] - hand_pos[..., 1, 2]) ** 2)
    r = prox * z_above * r_sep * r_same
    return np.where(np_dist > HAND_NEAR_DIST, 0.0, r)


def r_contact(hand_dist: np.ndarray) -> np.ndarray:
    """Contact (spec 5): min over the two hands of max(0, 1 - e_k / 0.06)."""
    return _relu(1.0 - hand_dist / CONTACT_SOFT_DIST).min(axis=-1)


def r_lift(hand_near_point: np.ndarray, hand_contact: np.ndarray) -> np.ndarray:
    """Lift (spec 5): 1/2 sum over hands in contact of exp(-5 |h_k.z - 0.94|) (h_k: the held
    perimeter point, so the table's rim is lifted to carrying height); 0 with no contact."""
    per_hand = np.exp(-LIFT_SCALE * np.abs(hand_near_point[..., 2] - LIFT_HEIGHT))
    return 0.5 * np.where(hand_contact, per_hand, 0.0).sum(axis=-1)


# ---- carrying terms (shared) --------------------------------------------------------------------


def r_transport(centre_xy: np.ndarray, target_xy: np.ndarray, team_carrying: np.ndarray) -> np.ndarray:
    """Transport (spec 5, shared): exp(-0.15 |target_xy - c_xy|^2) while the whole team holds
    the table with both hands, else 0. Returns (E,)."""
    dist2 = np.sum((target_xy - centre_xy) ** 2, axis=-1)
    return np.where(team_carrying, np.exp(-TRANSPORT_SCALE * dist2), 0.0)


def r_align(
    root_pos: np.ndarray, heading: np.ndarray, table_pos: np.ndarray, target_pos: np.ndarray, team_carrying: np.ndarray
) -> np.ndarray:
    """Carry alignment (spec 5, shared; gated like r_transport): the agent farthest (3D root
    distance) from the target should face the carrying direction: max(0, f_far . unit(target -
    c)) in xy; 1 once the table centre is within 0.5 m (xy) of the target. Returns (E,)."""
    far = np.argmax(np.linalg.norm(root_pos - target_pos[:, None, :], axis=-1), axis=1)
    f_far = np.take_along_axis(heading, far[:, None, None], axis=1)[:, 0]
    to_target = target_pos[:, :2] - table_pos[:, :2]
    r = _relu(np.einsum("ec,ec->e", f_far, _unit(to_target)))
    r = np.where(np.linalg.norm(to_target, axis=-1) < ALIGN_DONE_DIST, 1.0, r)
    return np.where(team_carrying, r, 0.0)


def r_putdown(hand_pos: np.ndarray, hand_dist: np.ndarray, velocity: np.ndarray, putdown: np.ndarray) -> np.ndarray:
    """Putdown (spec 5): 0.8 * hand-height term + 0.2 * zero-velocity term after the putdown
    phase began (0 before). Height term: min over hands of exp(-5 |hand.z - 0.65|), 1 once
    neither hand is within 0.07 m of the table; zero-velocity term exp(-2 |v_xy|)."""
    height = np.exp(-PUTDOWN_HAND_SCALE * np.abs(hand_pos[..., 2] - PUTDOWN_HAND_HEIGHT)).min(axis=-1)
    released = (hand_dist >= PUTDOWN_RELEASE_DIST).all(axis=-1)
    height = np.where(released, 1.0, height)
    still = np.exp(-PUTDOWN_VEL_SCALE * np.linalg.norm(velocity, axis=-1))
    r = PUTDOWN_HEIGHT_WEIGHT * height + PUTDOWN_VEL_WEIGHT * still
    return np.where(putdown[:, None], r, 0.0)


# ---- total --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WeightedTerm:
    """One summand of a reward total: weight * (product of the named terms), or its square
    root with `sqrt` (the face term sqrt(r_face r_ang))."""

    weight: float
    factors: tuple[str, ...]
    sqrt: bool = False

    def value(self, t: dict[str, np.ndarray]) -> np.ndarray:
        v = t[self.factors[0]]
        for name in self.factors[1:]:
            v = v * t[name]
        return np.sqrt(v) if self.sqrt else v


# Terms computed from other terms (r_form = 0.75 r_cov + 0.25 r_ang, spec 5): needing one
# needs its inputs too.
TERM_INPUTS: dict[str, tuple[str, ...]] = {"r_form": ("r_cov", "r_ang")}


def weighted_sum(t: dict[str, np.ndarray], parts: list[WeightedTerm]) -> np.ndarray:
    """The raw weighted sum of `parts` over the (E, n) float64 term arrays `t`, in the parts'
    order; a zero-weight part is skipped (its terms may be uncomputed zeros)."""
    total = np.zeros_like(t["r_vel"])
    for part in parts:
        if part.weight != 0.0:
            total = total + part.weight * part.value(t)
    return total


def terms_needed(parts: list[WeightedTerm]) -> set[str]:
    """The terms a total of `parts` reads with a non-zero weight, and the terms those are
    computed from (TERM_INPUTS)."""
    need: set[str] = set()
    for part in parts:
        if part.weight != 0.0:
            for name in part.factors:
                need |= {name, *TERM_INPUTS.get(name, ())}
    return need


def teamhoi_parts(w: RewardWeights) -> list[WeightedTerm]:
    """The summands of spec 5 "Total" (see RewardWeights)."""
    return [
        WeightedTerm(w.pos, ("r_pos",)),
        WeightedTerm(w.vel, ("r_vel",)),
        WeightedTerm(w.face_ang, ("r_face", "r_ang"), sqrt=True),
        WeightedTerm(w.form, ("r_form",)),
        WeightedTerm(w.hand, ("r_hand", "r_cov")),
        WeightedTerm(w.contact, ("r_contact",)),
        WeightedTerm(w.lift, ("r_lift", "r_cov")),
        WeightedTerm(w.transport, ("r_transport",)),
        WeightedTerm(w.align, ("r_align",)),
        WeightedTerm(w.putdown, ("r_putdown",)),
    ]


def total_reward(t: dict[str, np.ndarray], w: RewardWeights) -> np.ndarray:
    """Raw weighted sum of spec 5 "Total" (skipped terms contribute nothing)."""
    return weighted_sum(t, teamhoi_parts(w))


def required_terms(w: RewardWeights) -> set[str]:
    """Terms that enter the total with a non-zero weight (directly or through a product)."""
    return terms_needed(teamhoi_parts(w))


# Terms held at 1 during the putdown phase (spec 5; only when the putdown weight is non-zero).
PUTDOWN_HELD_TERMS: tuple[str, ...] = (
    "r_hand",
    "r_contact",
    "r_transport",
    "r_lift",
    "r_align",
    "r_form",
    "r_ang",
    "r_cov",
    "r_face",
)


def compute_rewards(inputs: RewardInputs, weights: RewardWeights) -> RewardTerms:
    """All reward terms of spec 5 for one step, after the locking / holding rules.

    Locking rules (spec 5):
    - r_pos and r_vel are 1 under the near condition (inside the term functions);
    - r_pos is 1 while the whole team carries (every hand in contact), only when the transport
      weight is non-zero;
    - in the putdown phase r_hand, r_contact, r_transport, r_lift, r_align, r_form, r_ang,
      r_cov and r_face are held at 1, only when the putdown weight is non-zero.

    With `inputs.designated_idx` set, the CooHOI* variant of spec 11 is computed instead
    (see `coohoi_required_terms` / `coohoi_total_reward` for our reading of the spec):
    r_approach takes the places of r_pos and r_form, the formation terms r_form, r_cov and
    r_ang are not computed (reported as zeros), and the walking terms r_vel / r_face use the
    agent's designated point (distance and inward normal) instead of its nearest one.
    """
    g = derive_scene(inputs)
    e, n = inputs.num_envs, inputs.team_size
    coohoi = inputs.designated_idx is not None
    need = coohoi_required_terms(weights) if coohoi else required_terms(weights)
    zeros = np.zeros((e, n))
    t: dict[str, np.ndarray] = {name: zeros for name in TERM_NAMES}
    # The point the walking terms aim at: the nearest one (spec 5) or the designated one
    # (spec 11), with its xy distance and inward normal.
    walk_dist, walk_normal = g.np_dist, g.near_normal
    if coohoi:
        idx = np.asarray(inputs.designated_idx, dtype=np.int64)
        designated_xy = geo.gather_points(g.rim_world[..., :2], idx)
        walk_dist = np.linalg.norm(g.root_xy - designated_xy, axis=-1)
        walk_normal = geo.gather_points(g.normals_world, idx)
        if "r_approach" in need:
            t["r_approach"] = coohoi_approach_reward(g.root_xy, g.centre_xy, designated_xy)
            if weights.transport != 0.0:  # r_pos's carrying lock, for the term in its place
                t["r_approach"] = np.where(g.team_carrying[:, None], 1.0, t["r_approach"])
    if "r_pos" in need:
        t["r_pos"] = r_pos(g.np_dist)
        if weights.transport != 0.0:
            t["r_pos"] = np.where(g.team_carrying[:, None], 1.0, t["r_pos"])
    if "r_vel" in need:
        t["r_vel"] = r_vel(g.velocity, walk_normal, walk_dist)
    if "r_face" in need:
        t["r_face"] = r_face(g.heading, walk_normal, g.root_xy, g.centre_xy, walk_dist)
    if "r_ang" in need:
        t["r_ang"] = r_ang(g.root_xy, g.centre_xy)
    if "r_cov" in need:
        frame = inputs.coverage_frame or default_coverage_frame(g.span)
        t["r_cov"] = np.broadcast_to(r_cov(g.near_idx, g.points_local, frame)[:, None], (e, n))
    if "r_form" in need:
        t["r_form"] = r_form(t["r_cov"][:, 0], t["r_ang"])
    if "r_hand" in need:
        t["r_hand"] = r_hand(g.hand_pos, g.hand_near_point, g.hand_dist, g.np_dist)
    if "r_contact" in need:
        t["r_contact"] = r_contact(g.hand_dist)
    if "r_lift" in need:
        t["r_lift"] = r_lift(g.hand_near_point, g.hand_contact)
    target = geo.as_f64(inputs.target_pos)
    if "r_transport" in need:
        t["r_transport"] = np.broadcast_to(r_transport(g.centre_xy, target[:, :2], g.team_carrying)[:, None], (e, n))
    if "r_align" in need:
        r = r_align(geo.as_f64(inputs.root_pos), g.heading, geo.as_f64(inputs.table_pos), target, g.team_carrying)
        t["r_align"] = np.broadcast_to(r[:, None], (e, n))
    putdown = np.asarray(inputs.putdown, dtype=bool)
    if "r_putdown" in need:
        t["r_putdown"] = r_putdown(g.hand_pos, g.hand_dist, g.velocity, putdown)
        for name in PUTDOWN_HELD_TERMS:
            if name in need:
                t[name] = np.where(putdown[:, None], 1.0, t[name])
    total = coohoi_total_reward(t, weights) if coohoi else total_reward(t, weights)
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    return RewardTerms(
        **{name: f32(t[name]) for name in TERM_NAMES},
        total=f32(total),
        np_dist=f32(g.np_dist),
        hand_dist=f32(g.hand_dist),
        hand_contact=f32(g.hand_contact),
        computed=tuple(name for name in TERM_NAMES if name in need),
    )


# ---- CooHOI* reward total (spec 11) -----------------------------------------------------------
#
# Our reading of spec 11 ("an approach-angle reward replaces the formation and walking-position
# terms; no formation reward"), written down because the spec gives no weights:
# - r_approach takes the slots of r_pos and r_form, with their summed weight (0.2 + 0.6), so the
#   total weight sum(w) and hence the reward scale match TeamHOI's stage for stage;
# - the formation terms r_form, r_cov and r_ang are not computed: the face term
#   sqrt(r_face r_ang) becomes r_face, and the coverage gates of r_hand and r_lift are dropped
#   (the fixed designated points take over what coverage enforced);
# - the walking terms r_vel and r_face aim at the designated point instead of the nearest one
#   (distance, near condition and inward normal); the hand terms keep each hand's own nearest
#   perimeter point (spec 5), since a hand grips wherever it is;
# - r_approach inherits r_pos's lock (1 while the whole team carries, when the transport weight
#   is non-zero); the putdown holds of spec 5 apply unchanged to the terms that remain.


def coohoi_parts(w: RewardWeights) -> list[WeightedTerm]:
    """The summands of the CooHOI* total (spec 11, read as documented above):
    (w_pos + w_form) r_approach + w_vel r_vel + w_face_ang r_face + w_hand r_hand
    + w_contact r_contact + w_lift r_lift + w_tr r_tr + w_al r_al + w_put r_put."""
    return [
        WeightedTerm(w.pos + w.form, ("r_approach",)),
        WeightedTerm(w.vel, ("r_vel",)),
        WeightedTerm(w.face_ang, ("r_face",)),
        WeightedTerm(w.hand, ("r_hand",)),
        WeightedTerm(w.contact, ("r_contact",)),
        WeightedTerm(w.lift, ("r_lift",)),
        WeightedTerm(w.transport, ("r_transport",)),
        WeightedTerm(w.align, ("r_align",)),
        WeightedTerm(w.putdown, ("r_putdown",)),
    ]


def coohoi_required_terms(w: RewardWeights) -> set[str]:
    """Terms of the CooHOI* total (spec 11) that have a non-zero weight."""
    return terms_needed(coohoi_parts(w))


def coohoi_total_reward(t: dict[str, np.ndarray], w: RewardWeights) -> np.ndarray:
    """Raw weighted sum of the CooHOI* variant (spec 11, `coohoi_parts`)."""
    return weighted_sum(t, coohoi_parts(w))


# ---- CooHOI* baseline pieces (spec 11) ----------------------------------------------------------


def ccw_order_from_bottom_left(xy: np.ndarray) -> np.ndarray:
    """Order (..., M) of points (..., M, 2) (relative to the object centre) counter-clockwise,
    starting from the bottom-left direction (angle -3 pi / 4), as spec 11 sorts both the
    contact points and the agents."""
    ang = np.arctan2(xy[..., 1], xy[..., 0])
    start = -0.75 * np.pi
    return np.argsort(np.mod(ang - start, 2 * np.pi), axis=-1, kind="stable")


def coohoi_fixed_contact_points(points_local: np.ndarray, n: int) -> np.ndarray:
    """Indices (n,) of the n designated contact points of CooHOI* (spec 11): n perimeter points
    evenly spaced in index (so in arc length / angle), starting from the bottom-left corner
    point (index 0), in counter-clockwise order."""
    k = points_local.shape[0]
    if not 1 <= n <= k:
        raise ValueError(f"team size must be in 1..{k}, got {n}")
    return (np.arange(n) * k) // n


def coohoi_assign_contact_points(
    root_xy: np.ndarray, centre_xy: np.ndarray, point_idx: np.ndarray, points_world_xy: np.ndarray
) -> np.ndarray:
    """One-to-one assignment of designated points to agents (spec 11): both the agents (by
    their angle about the object centre) and the points are sorted counter-clockwise from the
    bottom-left and matched in that order.

    Args: root_xy (E, n, 2); centre_xy (E, 2); point_idx (n,) designated perimeter indices;
    points_world_xy (E, K, 2). Returns (E, n) the perimeter index assigned to each agent.
    """
    e, n = root_xy.shape[:2]
    if point_idx.shape != (n,):
        raise ValueError(f"point_idx must have shape ({n},), got {point_idx.shape}")
    pts = points_world_xy[:, point_idx] - centre_xy[:, None]
    pts_order = ccw_order_from_bottom_left(pts)  # (E, n) point ranks -> designated slot
    agent_order = ccw_order_from_bottom_left(root_xy - centre_xy[:, None])  # (E, n)
    assigned = np.empty((e, n), dtype=np.int64)
    rows = np.arange(e)[:, None]
    assigned[rows, agent_order] = point_idx[pts_order]
    return assigned


def coohoi_approach_reward(root_xy: np.ndarray, centre_xy: np.ndarray, designated_xy: np.ndarray) -> np.ndarray:
    """Approach-angle reward of CooHOI* (spec 11): (1 + cos(angle between object->agent and
    object->designated point)) / 2, (E, n)."""
    a = _unit(root_xy - centre_xy[:, None])
    b = _unit(designated_xy - centre_xy[:, None])
    return 0.5 * (1.0 + np.einsum("...c,...c->...", a, b))
