"""Best achievable formation reward r_form for a table and a team size (spec 5).

The learning benchmark (`teamhoi bench mover-formation`) reports the formation reward its
policy reaches as a fraction of the best any placement of the team can reach. Agents stand
at the walking term's ideal gap, 0.3 m outside a perimeter point along its outward normal,
one agent per point; the score of a placement is the team mean of
r_form = 0.75 r_cov + 0.25 r_ang, evaluated with the very functions the reward uses.

Search: exhaustive over all point subsets (modulo the table's rotation symmetry) while that
is at most `exhaustive_limit` placements, else the best of evenly spaced starts (every
rotation) refined by a first-improvement local search that moves one agent at a time by up
to `max_step` points.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np

from teamhoi.task import geometry as geo
from teamhoi.task.coverage import default_coverage_frame
from teamhoi.task.rewards import STAND_GAP, r_ang, r_cov, r_form


@dataclass(frozen=True)
class FormationBest:
    """Result of `best_formation`."""

    value: float  # best team-mean r_form
    indices: tuple[int, ...]  # perimeter point of each agent (sorted)
    exhaustive: bool  # True when every placement (up to symmetry) was scored
    evaluated: int  # placements scored


def _rotation_symmetry(kind: str | int, size: tuple[float, float], k: int) -> int:
    """Smallest index shift that leaves the score unchanged.

    The score is not invariant under every symmetry of the point set: r_cov measures along the
    table's fixed x and y axes. Rotating a placement by 90 degrees (a quarter of the points)
    maps those axes onto each other for round and square tables; for a rectangle only 180
    degrees does (half the points: the equal-arc-length points are centrally symmetric).
    """
    code = geo.table_kind_code(kind)
    w, d = size
    quarter_turn = code == geo.TABLE_KIND_ROUND or abs(w - d) < 1e-9
    if quarter_turn and k % 4 == 0:
        return k // 4
    return k // 2 if k % 2 == 0 else k


def formation_scores(
    points_local: np.ndarray, normals_local: np.ndarray, span: np.ndarray, idx: np.ndarray, batch: int = 20000
) -> np.ndarray:
    """Team-mean r_form of B placements idx (B, n) of agents 0.3 m outside their points."""
    idx = np.asarray(idx, dtype=np.int64)
    b, n = idx.shape
    k = points_local.shape[0]
    out = np.empty(b)
    pts_xy = points_local[:, :2]
    for s in range(0, b, batch):
        sel = idx[s : s + batch]
        m = sel.shape[0]
        root_xy = pts_xy[sel] - STAND_GAP * normals_local[sel]  # outside = against the inward normal
        rim_xy = np.broadcast_to(pts_xy, (m, k, 2))
        near, _ = geo.nearest_perimeter_index(root_xy, rim_xy)
        centre = np.zeros((m, 2))
        frame = default_coverage_frame(np.broadcast_to(span, (m, 2)))
        cov = r_cov(near, np.broadcast_to(points_local, (m, k, 3)), frame)
        out[s : s + m] = r_form(cov, r_ang(root_xy, centre)).mean(axis=1)
    return out


def _exhaustive_sets(k: int, n: int, sym: int) -> np.ndarray:
    """All n-subsets of range(k) whose smallest index is < sym (a rotation by sym maps any
    subset onto one of these, so nothing better is missed)."""
    rows = []
    for first in range(sym):
        for rest in itertools.combinations(range(first + 1, k), n - 1):
            rows.append((first,) + rest)
    return np.array(rows, dtype=np.int64).reshape(-1, n)


def _count_exhaustive(k: int, n: int, sym: int) -> int:
    return sum(math.comb(k - 1 - f, n - 1) for f in range(sym))


def best_formation(
    kind: str | int,
    size: tuple[float, float],
    n: int,
    *,
    k: int = geo.NUM_PERIMETER_POINTS,
    exhaustive_limit: int = 300_000,
    max_step: int = 4,
) -> FormationBest:
    """Best team-mean r_form of n agents around a table (see module docstring). Cached: the
    benchmark asks for the same (table, n) once per evaluated row."""
    if n < 1 or n > k:
        raise ValueError(f"team size n must be in 1..{k}, got {n}")
    return _best_formation_cached(
        kind, (float(size[0]), float(size[1])), int(n), int(k), int(exhaustive_limit), int(max_step)
    )


@functools.lru_cache(maxsize=256)
def _best_formation_cached(
    kind: str | int, size: tuple[float, float], n: int, k: int, exhaustive_limit: int, max_step: int
) -> FormationBest:
    pts, nrm, span = geo.perimeter_points(kind, size, k)
    if n == 1:
        return FormationBest(1.0, (0,), True, 1)  # r_cov = r_ang = 1 for a single agent
    sym = _rotation_symmetry(kind, size, k)
    if _count_exhaustive(k, n, sym) <= exhaustive_limit:
        sets = _exhaustive_sets(k, n, sym)
        scores = formation_scores(pts, nrm, span, sets)
        best = int(np.argmax(scores))
        return FormationBest(float(scores[best]), tuple(int(v) for v in sets[best]), True, len(sets))
    # Heuristic: evenly spaced starts at every rotation, then local search from the best few.
    base = np.round(np.arange(n) * k / n).astype(np.int64)
    starts = (base[None, :] + np.arange(k // n + 1)[:, None]) % k
    start_scores = formation_scores(pts, nrm, span, starts)
    evaluated = len(starts)
    best_val, best_set = -np.inf, starts[0]
    for s in np.argsort(-start_scores)[:4]:
        cur = starts[s].copy()
        cur_val = start_scores[s]
        improved = True
        while improved:
            improved = False
            # All single-agent moves by -max_step..max_step, scored in one batch.
            moves = [(a, dlt) for a in range(n) for dlt in range(-max_step, max_step + 1) if dlt]
            cand = np.repeat(cur[None], len(moves), axis=0)
            for r, (a, dlt) in enumerate(moves):
                cand[r, a] = (cand[r, a] + dlt) % k
            valid = np.array([len(set(c.tolist())) == n for c in cand])
            cand = cand[valid]
            sc = formation_scores(pts, nrm, span, cand)
            evaluated += len(cand)
            j = int(np.argmax(sc))
            if sc[j] > cur_val + 1e-12:
                cur, cur_val, improved = cand[j], sc[j], True
        if cur_val > best_val:
            best_val, best_set = cur_val, cur
    return FormationBest(float(best_val), tuple(sorted(int(v) for v in best_set)), False, evaluated)


def best_even_formation(
    kind: str | int, size: tuple[float, float], n: int, *, k: int = geo.NUM_PERIMETER_POINTS
) -> FormationBest:
    """Best team-mean r_form over EVENLY SPACED placements only (indices round(i k / n) + s for
    every rotation s). A lower bound of `best_formation`; for the round table with n = 5 it is
    0.955 while uneven placements reach 0.969 (the exhaustive optimum)."""
    if n < 1 or n > k:
        raise ValueError(f"team size n must be in 1..{k}, got {n}")
    if n == 1:
        return FormationBest(1.0, (0,), True, 1)
    pts, nrm, span = geo.perimeter_points(kind, (float(size[0]), float(size[1])), k)
    base = np.round(np.arange(n) * k / n).astype(np.int64)
    starts = (base[None, :] + np.arange(k)[:, None]) % k
    scores = formation_scores(pts, nrm, span, starts)
    best = int(np.argmax(scores))
    return FormationBest(float(scores[best]), tuple(sorted(int(v) for v in starts[best])), False, len(starts))


def best_rotation_blind_formation(
    kind: str | int, size: tuple[float, float], n: int, *, k: int = geo.NUM_PERIMETER_POINTS, max_team_size: int = 3
) -> FormationBest:
    """Best team-mean r_form a policy can EXPECT on a round table when it cannot see the
    table's yaw: the best relative placement, averaged over all k rotations of it.

    Why it matters (a question for the spec, see docs/results/README.md):
    r_cov measures along the table's own x and y axes, and with spec 4's observations ALL in
    the heading frame nothing would show where a round table's axes are (the 64 perimeter
    points are rolled to start at the point nearest the agent, so turning the scene by one
    point spacing changes no observation; teammate and goal cues are relative; the table's
    yaw at reset is 0 and spawn angles uniform). Such a policy places its team at a uniformly
    random rotation: n = 2 can expect 0.560 of the optimum's 0.700 (80%). Our object token
    keeps the hand vectors in WORLD axes (the conformance vectors demand it), which reveals
    the agent's world yaw and so the axes of an unmoved table: trained policies can exceed this
    bound (docs/results/README.md). Exhaustive over relative placements
    (first agent at index 0); n <= max_team_size (the count grows as k^(n-1)).
    """
    if geo.table_kind_code(kind) != geo.TABLE_KIND_ROUND:
        raise ValueError(f"kind must be 'round' (box tables show their axes), got {kind!r}")
    if not 1 <= n <= max_team_size:
        raise ValueError(f"team size n must be in 1..{max_team_size}, got {n}")
    if n == 1:
        return FormationBest(1.0, (0,), True, 1)
    pts, nrm, span = geo.perimeter_points(kind, (float(size[0]), float(size[1])), k)
    rel = np.array([(0,) + c for c in itertools.combinations(range(1, k), n - 1)], dtype=np.int64)
    rotated = (rel[:, None, :] + np.arange(k)[None, :, None]) % k  # (R, k, n)
    scores = formation_scores(pts, nrm, span, rotated.reshape(-1, n)).reshape(len(rel), k).mean(axis=1)
    best = int(np.argmax(scores))
    return FormationBest(float(scores[best]), tuple(int(v) for v in rel[best]), True, int(rotated.shape[0] * k))
