"""`teamhoi eval`: evaluate a policy with the paper's metrics (spec 10), per table and team size,
or over the grids of the paper's tables (spec 12) side by side with the reported figures.

    teamhoi eval --checkpoint runs/finetune [--team-sizes 2,4,8] [--tables square,rectangle,round]
                 [--episodes 100] [--body humanoid|mover] [--deterministic] [--json out.json]
    teamhoi eval --tables paper --checkpoint C [--baseline C2 ...] --out DIR [--paper-tables 1,3,4]
                 [--cells 'large_*:16,square:*'] [--episodes 10000] [--ray --workers 8 [--ray-address auto]]
    teamhoi eval ... --export DIR [--export-episodes K]          # scene npz + BVH per agent + table
    teamhoi eval ... --video out.mp4 [--video-episodes 4 --video-layout tile|sequence]
                 [--camera follow|team|top|fixed] [--video-cell square:4]
    teamhoi eval --random-policy --team-sizes 2 --episodes 8      # labelled baseline / smoke run
    teamhoi eval --team-sizes 4 --tables square --episodes 4      # the shipped mover team (assets/policies)

Episodes of every cell run in shards of --shard-episodes, each seeded from (seed, cell, shard)
alone (teamhoi.evaluation.shards): in this process, or spread over Ray workers with --ray; the
merged figures are the same either way. Prints one row per (table, team size) in the layout of
the paper's Table 1 (SR %, d m, t_coop %, |J| m/s^3) with a 95% Wilson interval for SR;
--out DIR writes DIR/tables.md and DIR/tables.json (teamhoi.evaluation.tables), --json the
rows and every episode's metrics. The paper averages 10,000 episodes per configuration; the
intervals say how far a smaller run can be trusted.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from teamhoi.commands.argtypes import positive_int, team_sizes
from teamhoi.constants import BODY_KINDS, STAGES, VIDEO_CAMERAS, body_kind
from teamhoi.evaluation import grid as G
from teamhoi.evaluation.grid import Cell
from teamhoi.evaluation.policy import EvalPolicy, PolicySpec
from teamhoi.evaluation.runner import episode_records, format_table, json_safe, summarize
from teamhoi.evaluation.shards import (
    CellEpisodes,
    EnvChoice,
    Shard,
    ShardResult,
    load_shards,
    merge,
    plan_shards,
    run_local,
    save_shard,
)
from teamhoi.evaluation.tables import PolicyColumn, build_document, render_markdown, write_tables
from teamhoi.evaluation.video import render_recordings
from teamhoi.sim.tables import is_table_path, list_tables, load_table

log = logging.getLogger(__name__)

DEFAULT_TABLES = ["square", "rectangle", "round"]
DEFAULT_TEAM_SIZES = [2, 4, 8]


def _name_list(text: str) -> list[str]:
    names = [x.strip() for x in text.split(",") if x.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"--tables must be 'paper' or comma-separated table names, got {text!r}")
    return names


def _patterns(text: str) -> list[str]:
    pats = [x.strip() for x in text.split(",") if x.strip()]
    if not pats or any(":" not in p for p in pats):
        raise argparse.ArgumentTypeError(
            f"--cells must be comma-separated TABLE:N patterns (fnmatch), e.g. 'large_*:16,square:*'; got {text!r}"
        )
    return pats


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # in this order in --help and its usage line: each helper adds a run of neighbouring flags
    _add_policy_arguments(parser)
    _add_grid_arguments(parser)
    _add_out_arguments(parser)
    _add_ray_arguments(parser)
    _add_environment_arguments(parser)
    _add_weights_arguments(parser)
    _add_runner_arguments(parser)
    _add_export_arguments(parser)
    _add_video_arguments(parser)
    parser.add_argument("--json", metavar="OUT.json", default=None, help="write the results as JSON")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_policy_arguments(parser: argparse.ArgumentParser) -> None:
    """The evaluated policy and its baselines."""
    src = parser.add_mutually_exclusive_group()
    src.add_argument(
        "--checkpoint",
        metavar="PATH_OR_RUN_DIR",
        help="training checkpoint (policy/ckpt_*.pt), deployable policy (policy.safetensors + "
        "policy.json) or run folder of any mode (its newest policy checkpoint); default: the "
        "trained mover team shipped under assets/policies/mover_carry/ "
        "(teamhoi.train.policy_export.SHIPPED_POLICY)",
    )
    src.add_argument(
        "--random-policy",
        action="store_true",
        help="uniform random actions: a labelled baseline / smoke test, not a trained policy",
    )
    parser.add_argument(
        "--baseline",
        action="append",
        default=[],
        metavar="CHECKPOINT",
        help="also evaluate this checkpoint (e.g. a CooHOI* model) on the same episodes and add "
        "its columns; repeatable (CooHOI*-2, -4, -8); a coohoi_star_<k> preset gets the "
        "paper's CooHOI*-k figures beside it",
    )


def _add_grid_arguments(parser: argparse.ArgumentParser) -> None:
    """The cells (table, team size) evaluated and the episodes of each."""
    parser.add_argument(
        "--team-sizes",
        type=team_sizes,
        default=None,
        help="comma-separated n (default 2,4,8); with --tables paper: keep only these sizes",
    )
    parser.add_argument(
        "--tables",
        type=_name_list,
        default=None,
        help="'paper' (the grids of the paper's Tables 1, 3, 4; see --paper-tables) or "
        "comma-separated tables: names (assets/tables; default square,rectangle,round) or "
        "paths of table YAML files",
    )
    parser.add_argument("--paper-tables", default="1,3,4", help="with --tables paper: which tables (default 1,3,4)")
    parser.add_argument(
        "--cells",
        type=_patterns,
        default=None,
        help="keep only the cells whose TABLE:N matches one of these fnmatch patterns, e.g. 'large_*:16,square:*'",
    )
    parser.add_argument(
        "--episodes",
        type=positive_int,
        default=100,
        help="episodes per (table, team size) (default 100; the paper uses 10,000)",
    )
    parser.add_argument(
        "--shard-episodes",
        type=positive_int,
        default=64,
        help="episodes per shard, the unit of work of a worker (default 64)",
    )


def _add_out_arguments(parser: argparse.ArgumentParser) -> None:
    """The tables' folder and what happens to an earlier evaluation there."""
    parser.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="write DIR/tables.md and DIR/tables.json (and each finished shard in DIR/shards/)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="with --out: take the shards an earlier run of the same command finished from "
        "DIR/shards/ and run only the others",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="with --out: replace the tables.md / tables.json an earlier evaluation wrote there "
        "(without it such a DIR is refused)",
    )


def _add_ray_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ray", action="store_true", help="run the shards on Ray workers (each its own process)")
    parser.add_argument("--workers", type=positive_int, default=2, help="Ray workers (default 2)")
    parser.add_argument(
        "--ray-address",
        default=None,
        help="join a running Ray cluster ('auto' or HOST:PORT; default: start a local Ray with one "
        "CPU per worker); its nodes must read the checkpoint paths",
    )


def _add_environment_arguments(parser: argparse.ArgumentParser) -> None:
    """The environment the evaluated policy runs in (by default its checkpoint's)."""
    parser.add_argument(
        "--body",
        choices=list(BODY_KINDS),
        default=None,
        help="agent body (default: the checkpoint's; humanoid for --random-policy)",
    )
    parser.add_argument(
        "--stage",
        choices=list(STAGES),
        default=None,
        help="environment stage (goal multiplier, reward weights; default: the checkpoint's, "
        "finetune for --random-policy)",
    )
    parser.add_argument(
        "--task-variant",
        choices=["teamhoi", "coohoi_star"],
        default=None,
        help="task observations/rewards (default: the checkpoint's; teamhoi for --random-policy)",
    )
    parser.add_argument(
        "--episode-length",
        type=positive_int,
        default=600,
        help="control steps per episode (default 600: the metrics of spec 10)",
    )


def _add_weights_arguments(parser: argparse.ArgumentParser) -> None:
    """Which of a checkpoint's weights act, and how."""
    parser.add_argument("--deterministic", action="store_true", help="mean actions instead of sampling")
    parser.add_argument(
        "--last-iterate",
        action="store_true",
        help="a checkpoint with averaged weights (shaping.policy_average_decay > 0): evaluate the last "
        "iterate's weights instead of the average (same as --weights last)",
    )
    parser.add_argument(
        "--weights",
        choices=["trained", "average", "last"],
        default="trained",
        help="which weights of the checkpoint: 'trained' (default) = the snapshot select_best_window "
        "kept when the run selected one, else the average when kept, else the last weights; "
        "'average' = the Polyak average; 'last' = the last iterate",
    )


def _add_runner_arguments(parser: argparse.ArgumentParser) -> None:
    """How each shard runs: its environments, seed and threads."""
    parser.add_argument(
        "--num-envs", type=positive_int, default=16, help="parallel environments per shard (default 16)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the reset distribution and action noise")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads per process (default 1)")


def _add_export_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--export",
        metavar="DIR",
        default=None,
        help="write each evaluated episode's motion: scene.npz, agent_<i>.bvh, table.bvh/.csv",
    )
    parser.add_argument(
        "--export-episodes",
        type=positive_int,
        default=None,
        help="export only the first K episodes of each cell (default: all)",
    )


def _add_video_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--video",
        metavar="OUT.mp4",
        default=None,
        help="also render evaluated episodes of one cell (--video-cell) as MP4",
    )
    parser.add_argument("--video-episodes", type=positive_int, default=1, help="episodes in the video (default 1)")
    parser.add_argument(
        "--video-layout",
        choices=["tile", "sequence"],
        default="tile",
        help="several episodes side by side (tile, default) or one after another",
    )
    parser.add_argument(
        "--camera",
        choices=VIDEO_CAMERAS,
        default="follow",
        help="follow the team, table and goal (default); 'team': closer, the agents and the table "
        "only; from straight above; or fixed on the first frame",
    )
    parser.add_argument(
        "--video-cell",
        default=None,
        metavar="TABLE:N",
        help="which cell the video shows (default: the first evaluated)",
    )
    parser.add_argument("--video-size", default="640x360", help="video WIDTHxHEIGHT (default 640x360)")


def _video_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--video-size must be WIDTHxHEIGHT, e.g. 640x360; got {text!r}") from None
    if w < 16 or h < 16:
        raise SystemExit(f"--video-size must be at least 16x16, got {text!r}")
    return w, h


class _Usage(Exception):
    """A bad argument: printed as `teamhoi eval: ...`, exit status 2."""


def _grid(args):
    """(cells, paper table numbers or None)."""

    if args.tables == ["paper"]:
        try:
            numbers = G.parse_paper_tables(args.paper_tables)
        except ValueError as e:
            raise _Usage(str(e)) from None
        cells = G.paper_cells(numbers)
        if args.team_sizes is not None:
            cells = [c for c in cells if c.team_size in args.team_sizes]
    else:
        tables = [str(Path(t).resolve()) if is_table_path(t) else t for t in args.tables or DEFAULT_TABLES]
        known = list_tables()
        bad = [t for t in tables if t not in known and not is_table_path(t)]
        if bad:
            raise _Usage(f"unknown table(s) {bad}; allowed {known}, a table file's path, or 'paper'")
        for t in tables:
            try:
                load_table(t)
            except ValueError as e:
                raise _Usage(f"--tables: {e}") from None
        numbers = None
        cells = [G.Cell(t, n) for t in tables for n in (args.team_sizes or DEFAULT_TEAM_SIZES)]
    cells = G.select_cells(cells, args.cells)
    if not cells:
        raise _Usage(f"no cell left to evaluate (--cells {args.cells}, --team-sizes {args.team_sizes})")
    return cells, numbers


def _policies(args):
    """([(PolicySpec, policy, EnvChoice, PolicyColumn)], body) of the evaluated policy and baselines."""
    from teamhoi.train.policy_export import default_policy

    weights = "last" if args.last_iterate else args.weights
    if not args.random_policy and not args.checkpoint:
        args.checkpoint = str(default_policy())  # FileNotFoundError (one line) when none is shipped
    out = []
    if args.random_policy:
        body = args.body or "humanoid"
        spec = PolicySpec("random", action_dim=body_kind(body).action_dim, seed=args.seed)
        env = EnvChoice(
            args.stage or "finetune", body, args.task_variant or "teamhoi", args.episode_length, args.num_envs
        )
        pol = spec.build()
        out.append((spec, pol, env, PolicyColumn(pol.label, "TeamHOI", pol.describe())))
    for k, path in enumerate(([args.checkpoint] if args.checkpoint else []) + list(args.baseline)):
        spec = PolicySpec(
            "checkpoint", path=str(path), deterministic=args.deterministic, weights=weights, seed=args.seed
        )
        pol = spec.build()
        main = k == 0 and not args.random_policy
        body = (args.body if main else None) or pol.body
        env = EnvChoice(
            (args.stage if main else None) or pol.stage,
            body,
            (args.task_variant if main else None) or pol.task_variant,
            args.episode_length,
            args.num_envs,
            pol.body_options,
        )
        paper = paper_method(str(pol.config.get("preset", "")), main)
        out.append((spec, pol, env, PolicyColumn(pol.label, paper, pol.describe())))
    return out


def paper_method(preset: str, main: bool) -> str | None:
    """The paper's method whose figures go beside a checkpoint: CooHOI*-k for a CooHOI* preset
    (coohoi_star_<k>, or the mover curriculum's mover_coohoi_star_<k>_<stage>), else TeamHOI for
    the evaluated policy and none for another baseline."""
    m = re.match(r"(?:mover_)?coohoi_star_(\d+)", preset)
    return f"CooHOI*-{m.group(1)}" if m else ("TeamHOI" if main else None)


def _progress(total: int, enabled: bool):

    return Progress(
        TextColumn("[bold]eval[/] {task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("episodes"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        disable=not enabled,
    )


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.video and "MUJOCO_GL" not in os.environ:
        # must happen before MuJoCo is first imported (it picks the GL backend then)
        os.environ["MUJOCO_GL"] = "egl"
        log.warning("MUJOCO_GL not set: using 'egl' for offscreen rendering (set MUJOCO_GL=osmesa for OSMesa)")
    video_size = _video_size(args.video_size) if args.video else None
    try:
        return _run(args, video_size)
    except _Usage as e:
        print(f"teamhoi eval: {e}", file=sys.stderr)
        return 2


@dataclass
class _Setup:
    """What the arguments decide before any episode runs."""

    cells: list[Cell]
    paper_numbers: list[int] | None  # the paper tables laid out, or None for a plain grid
    runs: list[tuple[PolicySpec, EvalPolicy, EnvChoice, PolicyColumn]]  # the evaluated policy first
    video_cell: Cell
    plan: list[Shard]
    shards_dir: str | None  # where finished shards are saved (with --out)
    run_key: dict[str, Any]  # what a saved shard must match to be resumed
    resumed: list[ShardResult]  # the shards taken from an earlier run (--resume)

    @property
    def todo(self) -> list[Shard]:
        done = {r.shard.key for r in self.resumed}
        return [s for s in self.plan if s.key not in done]


@dataclass
class _Evaluation:
    """The evaluation's result: the merged episodes and the per-cell figures of the evaluated policy."""

    merged: dict[tuple[int, Cell], CellEpisodes]
    rows: list[dict[str, Any]]  # one summary row per evaluated cell of policy 0
    episodes: list[dict[str, Any]]  # every episode's metrics of those cells
    seconds: float
    exported: list[dict[str, Any]]  # one entry per exported episode, in arrival order
    video_recordings: dict[int, Any]  # the video cell's recordings by episode index


def _run(args: argparse.Namespace, video_size: tuple[int, int] | None) -> int:
    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    import torch

    torch.set_num_threads(args.threads)
    setup = _setup(args)
    _print_setup(args, setup)
    result = _evaluate(args, setup)
    if not result.rows:
        print(f"teamhoi eval: no cell could be evaluated: {result.merged[(0, setup.cells[0])].error}", file=sys.stderr)
        return 2
    _print_summary(args, setup, result)
    settings = _settings(args, setup, result.seconds)
    if args.out:
        _write_tables(args, setup, result, settings)
    if args.export:
        _write_export_index(args, setup, result)
    video = None
    if args.video:
        assert video_size is not None  # run() parses --video-size whenever --video is given
        video = _write_video(args, setup, result, video_size)
        if video is None:
            return 1
    if args.json:
        _write_json(args, setup, result, settings, video)
    return 0


def _setup(args: argparse.Namespace) -> _Setup:
    """The grid, the policies, the video cell and the shard plan, or _Usage for a bad argument
    (refused before anything is evaluated or written)."""
    cells, numbers = _grid(args)
    _check_out(args)
    try:
        runs = _policies(args)
    except (FileNotFoundError, ValueError) as e:
        raise _Usage(str(e)) from None
    video_cell = _video_cell(args, cells)
    plan = plan_shards(
        len(runs), cells, args.episodes, args.shard_episodes, args.seed, _recorded(args, cells, video_cell)
    )
    shards_dir = os.path.join(args.out, "shards") if args.out else None
    run_key = {
        "policies": [r[3].description for r in runs],
        "envs": [asdict(r[2]) for r in runs],
        "threads": args.threads,
    }
    resumed: list[ShardResult] = []
    if args.resume:
        try:
            resumed = load_shards(shards_dir, plan, run_key)
        except ValueError as e:
            raise _Usage(str(e)) from None
        print(f"resume: {len(resumed)} of {len(plan)} shard(s) taken from {shards_dir}")
    return _Setup(cells, numbers, runs, video_cell, plan, shards_dir, run_key, resumed)


def _check_out(args: argparse.Namespace) -> None:
    """The refusals of --out, --resume and --force."""
    if args.tables == ["paper"] and not args.out:
        raise _Usage("--tables paper needs --out DIR (tables.md and tables.json are written there)")
    if args.resume and not args.out:
        raise _Usage("--resume needs --out DIR (the folder of the run to resume)")
    if args.out and not (args.resume or args.force):
        held = [name for name in ("tables.md", "tables.json") if os.path.exists(os.path.join(args.out, name))]
        if held:
            raise _Usage(
                f"--out {args.out} already holds {' and '.join(held)} of an earlier evaluation: pass --force "
                "to replace them, --resume to finish that evaluation, or choose another --out"
            )


def _video_cell(args: argparse.Namespace, cells: list[Cell]) -> Cell:
    """The cell --video-cell names (one of the evaluated), by default the first evaluated."""
    if not args.video_cell:
        return cells[0]
    table, _, n = args.video_cell.rpartition(":")
    table = str(Path(table).resolve()) if is_table_path(table) else table  # as the cells hold it
    video_cell = Cell(table, int(n)) if n.isdigit() else None
    if video_cell is None or video_cell not in cells:
        raise _Usage(
            f"--video-cell {args.video_cell!r} is not an evaluated cell; evaluated: "
            f"{[c.key for c in cells][:12]}{' ...' if len(cells) > 12 else ''}"
        )
    return video_cell


def _export_count(args: argparse.Namespace) -> int:
    """How many of each cell's first episodes --export writes (0 without --export)."""
    return min(args.episodes, args.export_episodes or args.episodes) if args.export else 0


def _recorded(args: argparse.Namespace, cells: list[Cell], video_cell: Cell) -> dict[Cell, int]:
    """The recording plan: how many of each cell's first episodes keep their motion (export, video)."""
    record: dict[Cell, int] = {}
    if args.export:
        record = {c: _export_count(args) for c in cells}
    if args.video:
        record[video_cell] = max(record.get(video_cell, 0), min(args.video_episodes, args.episodes))
    return record


def _print_setup(args: argparse.Namespace, setup: _Setup) -> None:
    for i, (_, pol, env, _) in enumerate(setup.runs):
        print(f"policy {i}{' (baseline)' if i else ''}: {pol.label}")
        options = env.body_options.describe()
        print(
            f"  settings: body {env.body}{f' ({options})' if options else ''}, stage {env.stage}, "
            f"task variant {env.task_variant}"
        )
    print(
        f"grid: {len(setup.cells)} cell(s), {args.episodes} episodes of {args.episode_length} steps each, "
        f"{len(setup.plan)} shard(s) of <= {args.shard_episodes} episodes, {args.num_envs} envs per shard, "
        f"seed {args.seed}" + (f", on {args.workers} Ray worker(s)" if args.ray else ", in this process")
    )


def _evaluate(args: argparse.Namespace, setup: _Setup) -> _Evaluation:
    """Run the shards not resumed, with a progress bar; export files are written as shards arrive."""
    exported: list[dict[str, Any]] = []
    video_recordings: dict[int, Any] = {}
    export_k = _export_count(args)

    def keep_recordings(r: ShardResult) -> None:
        """Write export files as shards arrive (bounded memory); keep the video's episodes."""
        # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
        from teamhoi.evaluation.export import episode_folder, write_episode

        cell = r.shard.cell
        for j, ep in enumerate(r.episodes):
            if ep.recording is None:
                continue
            index = r.shard.first_episode + j
            if index < export_k:
                entry = write_episode(ep.recording, episode_folder(args.export, cell.table, cell.team_size, index))
                exported.append({"cell": cell.key, "episode": index, **entry})
            if args.video and cell == setup.video_cell and index < args.video_episodes:
                video_recordings[index] = ep.recording
            ep.recording = None

    plan, resumed = setup.plan, setup.resumed
    total = sum(s.episodes for s in plan)
    t0 = time.perf_counter()
    with _progress(total, not args.no_progress) as bar:
        task = bar.add_task(
            f"{len(resumed)}/{len(plan)} shards", total=total, completed=sum(r.shard.episodes for r in resumed)
        )
        done_shards = [len(resumed)]

        def on_result(r: ShardResult) -> None:
            keep_recordings(r)
            if setup.shards_dir:
                save_shard(setup.shards_dir, r, setup.run_key)
            done_shards[0] += 1
            if args.ray or r.error is not None:  # local shards advance the bar episode by episode
                bar.advance(task, r.shard.episodes)
            bar.update(task, description=f"{done_shards[0]}/{len(plan)} shards ({r.shard.cell.key})")
            if r.error is not None and r.shard.index == 0:
                log.warning("policy %d, %s: not evaluated: %s", r.shard.policy, r.shard.cell.key, r.error)

        results = _run_shards(args, setup, on_result, progress=lambda k: bar.advance(task, k))
    merged = merge(plan, resumed + results)
    seconds = time.perf_counter() - t0
    rows, episodes = _summary_rows(setup.cells, merged)
    return _Evaluation(merged, rows, episodes, seconds, exported, video_recordings)


def _run_shards(
    args: argparse.Namespace,
    setup: _Setup,
    on_result: Callable[[ShardResult], None],
    progress: Callable[[int], None],
) -> list[ShardResult]:
    """The shards still to do, on Ray workers (--ray) or in this process."""
    todo = setup.todo
    if not todo:
        return []
    if args.ray:
        from services.evaluation.ray_pool import run_on_ray

        return run_on_ray(
            todo,
            [r[0] for r in setup.runs],
            [r[2] for r in setup.runs],
            args.workers,
            address=args.ray_address,
            torch_threads=args.threads,
            on_result=on_result,
        )
    return run_local(
        todo, [r[1] for r in setup.runs], [r[2] for r in setup.runs], on_result=on_result, progress=progress
    )


def _summary_rows(
    cells: list[Cell], merged: dict[tuple[int, Cell], CellEpisodes]
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(one summary row per cell the evaluated policy ran on, every episode's metrics of those cells)."""
    rows: list[dict[str, Any]] = []
    episodes: list[dict[str, Any]] = []
    for c in cells:
        ce = merged[(0, c)]
        if ce.error:
            continue
        row = summarize([r.metrics for r in ce.episodes], c.team_size, c.table)
        row["seconds"] = ce.seconds
        rows.append(row)
        episodes += episode_records([r.metrics for r in ce.episodes])
    return rows, episodes


def _print_summary(args: argparse.Namespace, setup: _Setup, result: _Evaluation) -> None:
    cells, merged = setup.cells, result.merged
    print()
    print(format_table(result.rows))
    print(
        f"\n{len(result.rows)} configuration(s) in {result.seconds:.1f} s. SR: success rate with a 95% "
        "Wilson interval; d: final distance (0.03 m for successes); t_coop and |J| over the episodes with a "
        "transport window ('windows'), the others left out (spec 10)."
    )
    for error in sorted({e for c in cells if (e := merged[(0, c)].error)}):
        keys = [c.key for c in cells if merged[(0, c)].error == error]
        print(f"not evaluated ({len(keys)} cell(s): {', '.join(keys)}): {error}")
    if args.random_policy:
        print("NOTE: these are the figures of a RANDOM policy (baseline / smoke test), not of a trained one.")


def _settings(args: argparse.Namespace, setup: _Setup, seconds: float) -> dict[str, Any]:
    """The settings tables.json and --json record (those of the evaluated policy's environment)."""
    env0 = setup.runs[0][2]
    return {
        "body": env0.body,
        "stage": env0.stage,
        "task_variant": env0.task_variant,
        "body_options": env0.body_options.as_dict(),
        "episodes": args.episodes,
        "episode_length": args.episode_length,
        "num_envs": args.num_envs,
        "seed": args.seed,
        "deterministic": bool(args.deterministic),
        "shard_episodes": args.shard_episodes,
        "runner": f"ray ({args.workers} workers)" if args.ray else "local (one process)",
        "cells": [c.key for c in setup.cells],
        "paper_tables": setup.paper_numbers,
        "seconds": seconds,
    }


def _write_tables(args: argparse.Namespace, setup: _Setup, result: _Evaluation, settings: dict[str, Any]) -> None:
    """--out: DIR/tables.json and DIR/tables.md (printed too for the paper's tables)."""
    numbers = setup.paper_numbers
    doc = build_document(result.merged, [r[3] for r in setup.runs], numbers, None if numbers else setup.cells, settings)
    js, md = write_tables(doc, args.out)
    if numbers:
        print()
        print(render_markdown(doc))
    print(f"tables written to {md} and {js}")


def _write_export_index(args: argparse.Namespace, setup: _Setup, result: _Evaluation) -> None:
    """--export: DIR/export.json, the index of the episode folders written during the evaluation."""
    order = {c.key: i for i, c in enumerate(setup.cells)}
    exported = result.exported
    exported.sort(key=lambda e: (order[e["cell"]], e["episode"]))  # Ray results arrive in any order
    manifest = os.path.join(args.export, "export.json")
    os.makedirs(args.export, exist_ok=True)
    with open(manifest, "w") as fh:
        json.dump(json_safe({"policy": setup.runs[0][3].description, "episodes": exported}), fh, indent=1)
    print(f"export: {len(exported)} episode(s) written under {args.export} (index {manifest})")


def _write_video(
    args: argparse.Namespace, setup: _Setup, result: _Evaluation, video_size: tuple[int, int]
) -> dict[str, Any] | None:
    """--video: the MP4 of the video cell's episodes; None (said on stderr) when it cannot be made."""
    video_cell = setup.video_cell
    if result.merged[(0, video_cell)].error:
        print(f"teamhoi eval: no video: {video_cell.key} was not evaluated", file=sys.stderr)
        return None
    recs = [result.video_recordings[i] for i in sorted(result.video_recordings)]
    short = "random policy" if args.random_policy else f"{os.path.basename(str(setup.runs[0][1].path))}"
    try:
        video = render_recordings(
            recs,
            args.video,
            width=video_size[0],
            height=video_size[1],
            camera=args.camera,
            layout=args.video_layout,
            title=short,
            episode_length=args.episode_length,
        )
    except RuntimeError as e:
        print(f"teamhoi eval: {e}", file=sys.stderr)
        return None
    print(
        f"video: {video['frames']} frames of {len(recs)} episode(s) of {video_cell.key} "
        f"({args.video_layout}, camera {args.camera}) written to {video['path']}"
    )
    return video


def _write_json(
    args: argparse.Namespace,
    setup: _Setup,
    result: _Evaluation,
    settings: dict[str, Any],
    video: dict[str, Any] | None,
) -> None:
    cells = setup.cells
    doc = {
        "policy": setup.runs[0][3].description,
        "baselines": [r[3].description for r in setup.runs[1:]],
        "settings": settings
        | {
            "team_sizes": sorted({c.team_size for c in cells}),
            "tables": list(dict.fromkeys(c.table for c in cells)),
        },
        "results": result.rows,
        "episodes": result.episodes,
        "video": None if video is None else {"path": video["path"], "frames": video["frames"]},
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as fh:
        json.dump(json_safe(doc), fh, indent=1)
    print(f"results written to {args.json}")
