"""`teamhoi motions`: reference motions: list, info, import, export, synth, play.

    teamhoi motions list [--dir assets/motions]
    teamhoi motions info FILE [--strict]          FILE: a clip or a dataset YAML
    teamhoi motions import SRC DST [--reverse] [--mirror] [--trim A B] [--fps F] [--ground]
                                   [--bvh-map FILE] [--subject-leg-length M] [--agent I]
    teamhoi motions export SRC DST                DST: .bvh or .npz (body transforms)
    teamhoi motions export scene.npz DST.bvh      an eval scene (teamhoi eval --export): every agent
                                                  as DST_agent<i>.bvh, the table as DST_table.bvh/.csv
    teamhoi motions synth [--out assets/motions] [--check]
    teamhoi motions play FILE --out clip.mp4 [--width 640 --height 480 --fps 30]
    teamhoi motions play scene.npz --out team.mp4 [--camera follow|team|top|fixed]   the whole team + table

`info` exits 1 if any clip fails to load or validate; with --strict also if a quality check
(foot skating, joint limits, ground penetration; teamhoi.motion.quality) fails.
Top-level imports stay light (stdlib + numpy): the library is imported inside `run`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from teamhoi.constants import VIDEO_CAMERAS
from teamhoi.evaluation.video import render_recordings
from teamhoi.motion import ops, synth
from teamhoi.motion.clip import MotionError
from teamhoi.motion.dataset import read_dataset_yaml
from teamhoi.motion.formats import amass, load_clip, save_clip
from teamhoi.motion.play import offscreen_mujoco, render_clip
from teamhoi.motion.quality import evaluate

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_MOTIONS_DIR = REPO_ROOT / "assets" / "motions"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")

    p = sub.add_parser("list", help="list the built-in reference sets and clips")
    p.add_argument("--dir", type=Path, default=DEFAULT_MOTIONS_DIR, help="folder of clips and dataset YAML files")

    p = sub.add_parser("info", help="frames, fps, duration, speed, foot skating, joint limits per clip")
    p.add_argument("file", type=Path, help="a clip (.npy poselib, .npz, .bvh) or a dataset YAML")
    p.add_argument("--strict", action="store_true", help="exit 1 also when a quality check fails")
    p.add_argument("--agent", type=int, default=None, help="team rollout .npz: which agent")

    p = sub.add_parser("import", help="convert a clip (poselib .npy, AMASS .npz, BVH) to our .npz")
    p.add_argument("src", type=Path)
    p.add_argument("dst", type=Path, help="output clip (.npz ours, .bvh, or .npy poselib)")
    p.add_argument("--bvh-map", type=Path, default=None, help="BVH joint mapping YAML (default: our own BVH naming)")
    p.add_argument(
        "--subject-leg-length", type=float, default=None, help="AMASS: subject hip-to-ankle length in m (default 0.90)"
    )
    p.add_argument("--agent", type=int, default=None, help="team rollout .npz: which agent")
    p.add_argument(
        "--trim", type=float, nargs=2, metavar=("START", "END"), default=None, help="keep START..END seconds"
    )
    p.add_argument("--reverse", action="store_true", help="time reversal (e.g. backward walking)")
    p.add_argument("--mirror", action="store_true", help="left-right mirror")
    p.add_argument("--fps", type=float, default=None, help="resample to this frame rate")
    p.add_argument("--ground", choices=("min", "percentile"), default=None, help="align the feet with z = 0")

    p = sub.add_parser("export", help="write a clip as BVH or as .npz of body transforms")
    p.add_argument("src", type=Path)
    p.add_argument("dst", type=Path, help=".bvh or .npz")
    p.add_argument("--agent", type=int, default=None, help="team rollout .npz: which agent")

    p = sub.add_parser("synth", help="rebuild the built-in reference set (deterministic)")
    p.add_argument("--out", type=Path, default=DEFAULT_MOTIONS_DIR)
    p.add_argument("--check", action="store_true", help="exit 1 if a generated clip fails a quality check")

    p = sub.add_parser("play", help="drive the MuJoCo humanoid kinematically through a clip, write an MP4")
    p.add_argument("file", type=Path, help="a clip file")
    p.add_argument("--out", type=Path, required=True, help="output .mp4")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--fps", type=float, default=30.0, help="video frame rate (clip is sampled at it)")
    p.add_argument("--agent", type=int, default=None, help="team rollout .npz: which agent")
    p.add_argument(
        "--camera",
        choices=VIDEO_CAMERAS,
        default="follow",
        help="eval scene .npz without --agent: camera of the team video",
    )


def run(args: argparse.Namespace) -> int:
    handlers = {"list": _list, "info": _info, "import": _import, "export": _export, "synth": _synth, "play": _play}
    return int(handlers[args.action](args) or 0)


# ---- actions ----------------------------------------------------------------------------------


def _list(args) -> int:

    folder = Path(args.dir)
    if not folder.is_dir():
        print(f"error: {folder}: not a folder", file=sys.stderr)
        return 1
    sets = sorted(folder.glob("*.yaml"))
    print(f"{folder}: {len(sets)} dataset files")
    for y in sets:
        entries = read_dataset_yaml(y)
        names = ", ".join(f"{e.file.stem}" + (f" x{e.weight:g}" if e.weight != 1 else "") for e in entries)
        print(f"  {y.name}: {len(entries)} clips: {names}")
    clips = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".npz", ".npy", ".bvh"))
    print(f"{len(clips)} clip files: " + ", ".join(p.name for p in clips))
    return 0


def _clip_paths(file: Path) -> tuple[list[Path], list[float]]:

    if file.suffix.lower() in (".yaml", ".yml"):
        entries = read_dataset_yaml(file)
        return [e.file for e in entries], [e.weight for e in entries]
    return [file], [1.0]


def _info(args) -> int:

    try:
        paths, weights = _clip_paths(args.file)
    except MotionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    load_errors = 0
    quality_failures = 0
    header = f"{'clip':24s} {'w':>4s} {'frames':>6s} {'fps':>5s} {'dur s':>6s} {'speed':>6s} {'steps':>5s} {'skate cm':>8s} {'limit viol':>10s} {'min foot cm':>11s}  result"
    print(header)
    for path, w in zip(paths, weights):
        try:
            clip = _load(path, args)
        except MotionError as e:
            load_errors += 1
            print(f"{path.name:24s} LOAD ERROR: {e}")
            continue
        q = evaluate(clip)
        fails = q.failures()
        quality_failures += bool(fails)
        viol = f"{q.limit_violation_frames}" + (
            f" ({q.max_limit_violation_deg:.0f}d)" if q.limit_violation_frames else ""
        )
        print(
            f"{path.name:24s} {w:4g} {q.frames:6d} {q.fps:5g} {q.duration:6.2f} {q.speed:6.2f} {q.steps:5d} "
            f"{100 * q.max_skate:8.2f} {viol:>10s} {100 * q.min_foot_height:11.2f}  "
            + ("ok" if not fails else "FAIL: " + "; ".join(fails))
        )
    print(f"{len(paths)} clips, {load_errors} failed to load, {quality_failures} failed quality checks")
    if load_errors:
        return 1
    if args.strict and quality_failures:
        return 1
    return 0


def _load(src: Path, args):

    kwargs = {}
    ext = src.suffix.lower()
    if ext == ".bvh" and getattr(args, "bvh_map", None) is not None:
        kwargs["mapping"] = args.bvh_map
    if ext == ".npz":
        if amass.is_amass_file(src):
            if getattr(args, "subject_leg_length", None) is not None:
                kwargs["subject_leg_length"] = args.subject_leg_length
        elif getattr(args, "agent", None) is not None:
            kwargs["agent"] = args.agent
    return load_clip(src, **kwargs)


def _load_edit_save(args, edit=None) -> int:
    """Load args.src, apply `edit` (Clip -> Clip) if given, write args.dst: the body of both
    `import` and `export`. A MotionError is printed and gives exit status 1."""

    try:
        clip = _load(args.src, args)
        if edit is not None:
            clip = edit(clip)
        save_clip(clip, args.dst)
    except MotionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"wrote {args.dst}: {clip.num_frames} frames at {clip.fps:g} fps ({clip.duration:.2f} s)")
    return 0


def _import(args) -> int:

    def edit(clip):
        if args.trim is not None:
            clip = ops.trim(clip, *args.trim)
        if args.reverse:
            clip = ops.reverse(clip)
        if args.mirror:
            clip = ops.mirror(clip)
        if args.fps is not None:
            clip = ops.resample(clip, args.fps)
        if args.ground is not None:
            clip = ops.ground_align(clip, mode=args.ground)
        return clip

    return _load_edit_save(args, edit)


def _is_scene(args) -> bool:
    """An eval scene file (teamhoi eval --export) read as a whole team (no --agent)."""
    # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.evaluation.export import is_scene_file

    return getattr(args, "agent", None) is None and is_scene_file(getattr(args, "src", None) or args.file)


def _export(args) -> int:
    if args.dst.suffix.lower() not in (".bvh", ".npz"):
        print(f"error: {args.dst}: export writes .bvh or .npz", file=sys.stderr)
        return 1
    if _is_scene(args):
        # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
        from teamhoi.evaluation.export import export_scene_bvh

        if args.dst.suffix.lower() != ".bvh":
            print(
                f"error: {args.dst}: a whole scene exports as .bvh (one per agent); for one agent's .npz "
                "pass --agent I",
                file=sys.stderr,
            )
            return 1
        try:
            paths = export_scene_bvh(args.src, args.dst)
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        print(f"wrote {len(paths)} files: " + ", ".join(str(p) for p in paths))
        return 0
    return _load_edit_save(args)


def _synth(args) -> int:

    written = synth.write_builtin_set(args.out)
    bad = 0
    for path in written:
        if path.suffix == ".npz":
            q = evaluate(load_clip(path))
            fails = q.failures()
            bad += bool(fails)
            print(
                f"{path.name:26s} {q.frames:4d} frames, skate {100 * q.max_skate:.2f} cm, min foot {100 * q.min_foot_height:.2f} cm  "
                + ("ok" if not fails else "FAIL: " + "; ".join(fails))
            )
        else:
            print(f"{path.name}")
    print(f"wrote {len(written)} files to {args.out}")
    return 1 if (args.check and bad) else 0


def _play_scene(args) -> int:
    # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.evaluation.export import load_scene

    try:
        rec = load_scene(args.file)
        info = render_recordings(
            [rec],
            args.out,
            width=args.width,
            height=args.height,
            fps=args.fps,
            camera=args.camera,
            title=args.file.parent.name,
        )
    except (ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(
        f"wrote {args.out}: {info['frames']} frames {args.width}x{args.height} of the {rec.team_size}-agent "
        f"{rec.table} scene, camera {args.camera}"
    )
    return 0


def _play(args) -> int:

    offscreen_mujoco()  # before the scene check below imports MuJoCo

    if _is_scene(args):
        return _play_scene(args)
    try:
        clip = _load(args.file, args)
        info = render_clip(clip, args.out, width=args.width, height=args.height, fps=args.fps)
    except MotionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except RuntimeError as e:  # rendering backend problems (no OSMesa/EGL)
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(
        f"wrote {args.out}: {info['frames']} frames {args.width}x{args.height} at {args.fps:g} fps, max FK error {100 * info['max_fk_error']:.3f} cm"
    )
    return 0
