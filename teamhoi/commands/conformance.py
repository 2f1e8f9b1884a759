"""`teamhoi conformance DIR`: check our task maths and AMP features against reference vectors.

DIR (default: the public vectors in tests/conformance/) holds `*.npz` files in the layout of
tests/conformance/README.md (`in_*` inputs,
`out_*` expected outputs; for amp_features.npz `{clip}_*` arrays). For every file the
inputs are run through OUR implementation and every expected output array is compared:

    rewards_n{n}.npz   teamhoi.task.rewards.compute_rewards (stage 1+2 weights)   abs 1e-3
    obs_n{n}.npz       teamhoi.task.observations (proprio, task obs, rim)         abs 1e-3
    jerk.npz           teamhoi.task.metrics.mean_abs_jerk                         rel 1e-2
    amp_features.npz   teamhoi.motion.conformance_amp.amp_conformance_outputs     abs 2e-3,
                       0.05 on the 28 joint-velocity entries (85..112) of each 125-value frame

One row per output array (file, array, max error, tolerance, ok); exit status 1 if any row
is not ok (a mismatch, a missing output, an unknown file, or a checker that is not
implemented or raised). The last line is `conformance: N/M arrays ok`.
"""

from __future__ import annotations

import argparse
import re
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from teamhoi.task import geometry as geo
from teamhoi.task.metrics import mean_abs_jerk
from teamhoi.task.observations import proprio_from_arrays, task_obs_from_arrays
from teamhoi.task.rewards import RewardInputs, RewardWeights, compute_rewards

REPO_ROOT = Path(__file__).resolve().parents[2]
# The public reference vectors ship with the project (data only); a private set of the same
# layout can be checked by passing its folder.
DEFAULT_DIR = REPO_ROOT / "tests" / "conformance"

TOL_TASK = 1e-3  # rewards and observations, absolute (ours agree to ~1e-5)
TOL_JERK_REL = 1e-2  # mean absolute jerk, relative
TOL_AMP = 2e-3  # AMP features: heights, rotations, root velocities, key bodies
TOL_AMP_JOINT_VEL = 0.05  # AMP joint velocities (float32 arccos in the reference)
AMP_FRAME_DIM = 125
AMP_JOINT_VEL_SLICE = slice(85, 113)  # entries 85..112 of each frame (spec 6)


@dataclass
class Row:
    """One line of the report: an output array (or a file-level problem)."""

    file: str
    name: str
    error: float | None  # max error in the row's metric; None when not computed
    tol: str
    ok: bool
    note: str = ""
    skipped: bool = False  # not checked because an input outside the vectors is absent (the CMU clips)


# ---- comparison helpers ------------------------------------------------------------------------


def _abs_row(file: str, name: str, ours: np.ndarray | None, ref: np.ndarray, tol: float) -> Row:
    if ours is None:
        return Row(file, name, None, f"{tol:g}", False, "our code produces no such output")
    ours = np.asarray(ours, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if ours.shape != ref.shape:
        return Row(file, name, None, f"{tol:g}", False, f"shape {ours.shape} != expected {ref.shape}")
    if ref.size == 0:
        return Row(file, name, 0.0, f"{tol:g}", True, "empty")
    err = np.abs(ours - ref)
    if not np.all(np.isfinite(ours)):
        return Row(file, name, float("nan"), f"{tol:g}", False, "non-finite values in our output")
    return Row(file, name, float(err.max()), f"{tol:g}", bool(err.max() <= tol))


def _rel_row(file: str, name: str, ours: np.ndarray, ref: np.ndarray, tol: float) -> Row:
    ours = np.asarray(ours, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if ours.shape != ref.shape:
        return Row(file, name, None, f"rel {tol:g}", False, f"shape {ours.shape} != expected {ref.shape}")
    if not np.all(np.isfinite(ours)):
        return Row(file, name, float("nan"), f"rel {tol:g}", False, "non-finite values in our output")
    # Relative error; an expected 0 (nothing counted) must be reproduced to 1e-9 absolute.
    rel = np.abs(ours - ref) / np.maximum(np.abs(ref), 1e-9 / tol)
    err = float(rel.max()) if rel.size else 0.0
    return Row(file, name, err, f"rel {tol:g}", err <= tol)


def _amp_row(file: str, name: str, ours: np.ndarray | None, ref: np.ndarray) -> Row:
    """AMP arrays: features / masked with the per-entry tolerances, quaternions up to sign."""
    tol_text = f"{TOL_AMP:g}"
    if ours is None:
        return Row(file, name, None, tol_text, False, "amp_conformance_outputs returned no such array")
    ours = np.asarray(ours, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if ours.shape != ref.shape:
        return Row(file, name, None, tol_text, False, f"shape {ours.shape} != expected {ref.shape}")
    if not np.all(np.isfinite(ours)):
        return Row(file, name, float("nan"), tol_text, False, "non-finite values in our output")
    err = np.abs(ours - ref)
    if name.endswith("_root_rot"):  # q and -q are the same rotation
        err = _quat_err(ours, ref)
    if ref.shape[-1] % AMP_FRAME_DIM == 0 and (name.endswith("_features") or name.endswith("_masked")):
        frames = err.reshape(err.shape[:-1] + (-1, AMP_FRAME_DIM))
        jv = np.zeros(AMP_FRAME_DIM, dtype=bool)
        jv[AMP_JOINT_VEL_SLICE] = True
        err_gen = float(frames[..., ~jv].max())
        err_jv = float(frames[..., jv].max())
        ok = err_gen <= TOL_AMP and err_jv <= TOL_AMP_JOINT_VEL
        return Row(
            file,
            name,
            err_gen,
            f"{TOL_AMP:g} / jv {TOL_AMP_JOINT_VEL:g}",
            ok,
            f"joint-velocity entries max {err_jv:.2e}",
        )
    e = float(err.max()) if err.size else 0.0
    return Row(file, name, e, tol_text, e <= TOL_AMP)


def _quat_err(ours: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Entry-wise error of quaternions (..., 4), taking the sign that matches best per row."""
    same = np.abs(ours - ref).max(axis=-1, keepdims=True)
    flip = np.abs(ours + ref).max(axis=-1, keepdims=True)
    return np.where(same <= flip, np.abs(ours - ref), np.abs(ours + ref))


def _outputs(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k[len("out_") :]: v for k, v in data.items() if k.startswith("out_")}


# ---- per-file checkers ---------------------------------------------------------------------------


def check_rewards(file: str, data: dict[str, np.ndarray], _dir: Path) -> list[Row]:

    inputs = RewardInputs.from_arrays(data)
    terms = compute_rewards(inputs, RewardWeights.stage2()).as_dict()
    pts, nrm, _ = geo.perimeter_points_batch(inputs.table_kind, inputs.table_size)
    terms["rim_world"], _ = geo.perimeter_to_world(
        pts, nrm, geo.as_f64(inputs.table_pos), geo.as_f64(inputs.table_quat)
    )
    return [_abs_row(file, name, terms.get(name), ref, TOL_TASK) for name, ref in _outputs(data).items()]


def check_obs(file: str, data: dict[str, np.ndarray], _dir: Path) -> list[Row]:

    ours = {
        "proprio": proprio_from_arrays(
            data["in_body_pos"], data["in_body_quat"], data["in_body_vel"], data["in_body_angvel"]
        ),
        "task_obs": task_obs_from_arrays(data).flat(),
    }
    pts, nrm, _ = geo.perimeter_points_batch(data["in_table_kind"], data["in_table_size"])
    ours["rim_world"], _ = geo.perimeter_to_world(
        pts, nrm, geo.as_f64(data["in_table_pos"]), geo.as_f64(data["in_table_quat"])
    )
    return [_abs_row(file, name, ours.get(name), ref, TOL_TASK) for name, ref in _outputs(data).items()]


def check_jerk(file: str, data: dict[str, np.ndarray], _dir: Path) -> list[Row]:

    ours = {
        "mean_abs_jerk": mean_abs_jerk(
            data["in_rim_traj"], data["in_start"], data["in_end"], float(np.asarray(data["in_delta_t"]))
        )
    }
    rows = []
    for name, ref in _outputs(data).items():
        if name in ours:
            rows.append(_rel_row(file, name, ours[name], ref, TOL_JERK_REL))
        else:
            rows.append(Row(file, name, None, f"rel {TOL_JERK_REL:g}", False, "our code produces no such output"))
    return rows


AMP_SUFFIXES = ("_features", "_masked", "_dof_pos", "_root_pos", "_root_rot")


def default_clips_dir(directory: Path) -> Path:
    """Where the CMU clips of amp_features.npz are looked for without --clips: beside the
    vectors' folder as the reference export lays them out (`../motions/cmu_amp`), or, for the
    vectors shipped in tests/conformance/, the checkout's sibling `shared/motions/cmu_amp`.
    The clips are not redistributed with the project."""
    beside = directory.parent / "motions" / "cmu_amp"
    if beside.is_dir() or directory.resolve() != DEFAULT_DIR.resolve():
        return beside
    return REPO_ROOT.parent / "shared" / "motions" / "cmu_amp"


def check_amp(file: str, data: dict[str, np.ndarray], directory: Path, clips_dir: Path | None = None) -> list[Row]:
    expected = {k: v for k, v in data.items() if k.endswith(AMP_SUFFIXES)}
    try:
        # deferred: an optional dependency
        from teamhoi.motion.conformance_amp import amp_conformance_outputs
    except ImportError as exc:
        return [Row(file, name, None, "-", False, f"not implemented ({exc})") for name in expected]
    clips_dir = clips_dir if clips_dir is not None else default_clips_dir(directory)
    if not clips_dir.is_dir():
        note = f"skipped: the CMU clips these vectors were made from are not at {clips_dir} (pass --clips DIR)"
        return [Row(file, "-", None, "-", False, note, skipped=True)]
    ours = amp_conformance_outputs(data, clips_dir)
    return [_amp_row(file, name, ours.get(name), ref) for name, ref in expected.items()]


CHECKERS: list[tuple[re.Pattern[str], Callable[[str, dict[str, np.ndarray], Path], list[Row]]]] = [
    (re.compile(r"^rewards_n\d+\.npz$"), check_rewards),
    (re.compile(r"^obs_n\d+\.npz$"), check_obs),
    (re.compile(r"^jerk\.npz$"), check_jerk),
    (re.compile(r"^amp_features\.npz$"), check_amp),
]


def check_file(path: Path, clips_dir: Path | None = None) -> list[Row]:
    """All rows of one file; problems that stop the check become failing rows."""
    checker = next((fn for pat, fn in CHECKERS if pat.match(path.name)), None)
    if checker is None:
        known = "rewards_n<N>.npz, obs_n<N>.npz, jerk.npz, amp_features.npz"
        return [Row(path.name, "-", None, "-", False, f"unknown file: no checker for this name (known: {known})")]
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as exc:  # a corrupt or unreadable file is a failed check, not a crash
        return [Row(path.name, "-", None, "-", False, f"cannot read: {type(exc).__name__}: {exc}")]
    try:
        rows = (
            check_amp(path.name, data, path.parent, clips_dir)
            if checker is check_amp
            else checker(path.name, data, path.parent)
        )
    except Exception as exc:
        last = traceback.extract_tb(exc.__traceback__)[-1]
        where = f"{Path(last.filename).name}:{last.lineno}"
        return [Row(path.name, "-", None, "-", False, f"checker raised {type(exc).__name__}: {exc} ({where})")]
    if not rows:
        rows = [Row(path.name, "-", None, "-", False, "file holds no expected output arrays")]
    return rows


# ---- command ------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "dir", nargs="?", default=str(DEFAULT_DIR), help=f"folder of reference *.npz files (default: {DEFAULT_DIR})"
    )
    parser.add_argument(
        "--clips",
        default=None,
        help="folder of the CMU AMP clips amp_features.npz was computed from (default: DIR/../motions/cmu_amp; "
        "for the shipped vectors the checkout's sibling shared/motions/cmu_amp); without them that file is skipped",
    )
    parser.add_argument("--failures-only", action="store_true", help="print only the rows that are not ok")


def _fmt_err(e: float | None) -> str:
    return "-" if e is None else f"{e:.2e}"


def print_rows(rows: list[Row], failures_only: bool = False) -> None:
    shown = [r for r in rows if not (failures_only and r.ok)]
    try:
        # deferred: an optional dependency
        from rich.console import Console
        from rich.table import Table
    except ImportError:  # rich is a pinned dependency; plain text keeps the command usable without it
        for r in shown:
            print(
                f"{r.file:20s} {r.name:24s} {_fmt_err(r.error):>10s} {r.tol:>16s} {'ok' if r.ok else 'FAIL':4s} {r.note}"
            )
        return
    table = Table(title="conformance", show_lines=False)
    for col, just in (
        ("file", "left"),
        ("array", "left"),
        ("max error", "right"),
        ("tolerance", "right"),
        ("ok", "center"),
        ("note", "left"),
    ):
        table.add_column(col, justify=just)
    for r in shown:
        table.add_row(r.file, r.name, _fmt_err(r.error), r.tol, "ok" if r.ok else "[bold red]FAIL[/]", r.note)
    Console(width=160).print(table)


def run(args: argparse.Namespace) -> int:
    directory = Path(args.dir)
    if not directory.is_dir():
        print(f"conformance: {directory} is not a folder")
        print("conformance: 0/0 arrays ok")
        return 1
    files = sorted(directory.glob("*.npz"))
    if not files:
        print(f"conformance: no *.npz files in {directory}")
        print("conformance: 0/0 arrays ok")
        return 1
    rows: list[Row] = []
    clips = getattr(args, "clips", None)
    for path in files:
        rows.extend(check_file(path, Path(clips) if clips else None))
    skipped = [r for r in rows if r.skipped]
    rows = [r for r in rows if not r.skipped]
    print_rows(rows, failures_only=getattr(args, "failures_only", False))
    for r in skipped:
        print(f"conformance: {r.file} {r.note}")
    for group, prefix in (("rewards", "rewards_"), ("observations", "obs_")):
        errs = [r.error for r in rows if r.file.startswith(prefix) and r.error is not None]
        if errs:
            print(f"max abs error, {group}: {max(errs):.2e}")
    n_ok = sum(r.ok for r in rows)
    print(f"conformance: {n_ok}/{len(rows)} arrays ok")
    return 0 if n_ok == len(rows) else 1


def main(argv: list[str] | None = None) -> int:
    """Standalone entry (`python -m teamhoi.commands.conformance DIR`), same as the CLI's."""
    parser = argparse.ArgumentParser(prog="teamhoi conformance", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
