"""`teamhoi play`: watch a trained policy: one team size on one table, rendered to an MP4.

    teamhoi play --checkpoint runs/smoke --team-size 2 [--table square] [--episodes 1]
                 [--out play.mp4] [--camera follow|team|top|fixed] [--stochastic] [--viewer]

The episodes are `teamhoi eval`'s (the same policy loading, environments, seeds and video
renderer, `teamhoi.evaluation.video`): `play` is `eval --video` on one cell, with the mean
action by default (a trained policy's behaviour; `--stochastic` samples as in training) and
the episode's figures printed. `--viewer` also replays the first episode in MuJoCo's
interactive viewer (`mujoco.viewer`), which needs a display; without one it is refused before
anything runs, and the MP4 is the way to watch.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from teamhoi.commands import eval as eval_command
from teamhoi.commands.argtypes import positive_int
from teamhoi.constants import MAX_TEAM_SIZE, VIDEO_CAMERAS
from teamhoi.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint",
        default=None,
        metavar="PATH_OR_RUN_DIR",
        help="training checkpoint (ckpt_*.pt), policy.safetensors or run folder (its newest); default: the "
        "trained mover team shipped under assets/policies/mover_carry/",
    )
    parser.add_argument(
        "--team-size",
        type=positive_int,
        required=True,
        metavar="N",
        help=f"agents in the team (1..{MAX_TEAM_SIZE}; sizes the policy was not trained on are zero-shot)",
    )
    parser.add_argument("--table", default="square", help="table: a name (assets/tables) or a table YAML file's path")
    parser.add_argument("--episodes", type=positive_int, default=1, help="episodes shown side by side")
    parser.add_argument("--out", default=None, metavar="OUT.mp4", help="video file (default: play_<table>_n<N>.mp4)")
    parser.add_argument(
        "--camera",
        choices=VIDEO_CAMERAS,
        default="follow",
        help="follow the team, table and goal; 'team': closer, the agents and the table only; "
        "from straight above; or fixed on the first frame",
    )
    parser.add_argument("--video-size", default="640x360", metavar="WxH", help="video size")
    parser.add_argument("--episode-length", type=positive_int, default=600, help="control steps per episode")
    parser.add_argument("--seed", type=int, default=0, help="seed of the episodes' resets and action noise")
    parser.add_argument(
        "--stochastic", action="store_true", help="sample actions as in training instead of taking the mean action"
    )
    parser.add_argument(
        "--viewer",
        action="store_true",
        help="also replay the first episode in MuJoCo's interactive viewer (needs a display)",
    )


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def eval_argv(args: argparse.Namespace, out: str, export_dir: str | None) -> list[str]:
    """The `teamhoi eval` command line of a play."""
    argv = [
        "--checkpoint",
        args.checkpoint,
        "--team-sizes",
        str(args.team_size),
        "--tables",
        args.table,
        "--episodes",
        str(args.episodes),
        "--shard-episodes",
        str(args.episodes),
        "--num-envs",
        str(args.episodes),
        "--episode-length",
        str(args.episode_length),
        "--seed",
        str(args.seed),
        "--video",
        out,
        "--video-episodes",
        str(args.episodes),
        "--camera",
        args.camera,
        "--video-size",
        args.video_size,
        "--no-progress",
    ]
    if not args.stochastic:
        argv.append("--deterministic")
    if export_dir:
        argv += ["--export", export_dir, "--export-episodes", "1"]
    return argv


def run(args: argparse.Namespace) -> int:

    if args.team_size > MAX_TEAM_SIZE:
        raise UserError(f"--team-size {args.team_size}: allowed 1..{MAX_TEAM_SIZE}")
    if args.viewer and not has_display():
        raise UserError(
            "--viewer: no display ($DISPLAY / $WAYLAND_DISPLAY unset); the MP4 (--out) is the way to watch here"
        )
    if args.checkpoint is None:
        from teamhoi.train.policy_export import default_policy

        try:
            args.checkpoint = str(default_policy())
        except FileNotFoundError as e:
            raise UserError(str(e)) from None
    if not Path(args.checkpoint).exists():
        raise UserError(
            f"--checkpoint {args.checkpoint!r}: no such file or folder; expected a run folder, a "
            "ckpt_*.pt file or a policy.safetensors"
        )
    out = args.out or f"play_{args.table}_n{args.team_size}.mp4"
    parser = argparse.ArgumentParser(prog="teamhoi play")
    eval_command.add_arguments(parser)
    with tempfile.TemporaryDirectory(prefix="teamhoi-play-") as export_dir:
        code = eval_command.run(parser.parse_args(eval_argv(args, out, export_dir if args.viewer else None)))
        if code == 0 and args.viewer:
            view_scene(next(Path(export_dir).rglob("scene.npz")))
    return code


def view_scene(scene_npz: Path) -> None:
    """Replay a recorded episode (scene.npz of `teamhoi eval --export`) in MuJoCo's passive
    viewer at its recorded rate, until the window is closed."""
    # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
    import mujoco
    import mujoco.viewer

    from teamhoi.evaluation.export import load_scene, scene_model

    rec = load_scene(scene_npz)
    model, _ = scene_model(rec.team_size, rec.table, rec.body)
    data = mujoco.MjData(model)
    print(f"viewer: {rec.num_frames} frames of the {rec.team_size}-agent {rec.table} episode; close the window to end")
    with mujoco.viewer.launch_passive(model, data) as viewer:
        t = 0
        while viewer.is_running():
            data.qpos[:] = rec.qpos[t % rec.num_frames]
            mujoco.mj_kinematics(model, data)
            viewer.sync()
            time.sleep(1.0 / float(rec.fps))
            t += 1
