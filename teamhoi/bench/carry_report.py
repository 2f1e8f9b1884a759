"""`teamhoi bench mover-carry-report RUN`: a finished `teamhoi bench mover-carry` folder as the
results a person looks at (issue 35, item 4), written to docs/results/ (--out):

- `mover_carry.md`: Table 1's comparison (every model of the bench, SR at n = 2, 4, 8 and
  zero-shot 12 / 16 with 95% Wilson intervals) beside the paper's figures, labelled as what
  they are (this run: movers; the paper: humanoids; spec 12 / teamhoi/evaluation/
  paper_results.yaml); TeamHOI's whole evaluated grid (Table 1 / 3 / 4 conditions, shapes
  pooled) beside the paper's figures; the reward terms of each stage's last iterations (which
  phase the training reaches);
- `mover_carry_curves.png`: the learning curves per stage (success per team size, and the
  phase reward terms, against the curriculum's agent-steps); one more PNG per other model;
- `mover_carry_frames.png`: a frame strip of the final policy with 2, 4 and 8 movers (one
  deterministic episode each, the video path's renderer `teamhoi.evaluation.video.SceneRenderer`
  with its follow camera and captions), at most 1 MB.

`--ship` also copies TeamHOI's final policy to assets/ (`teamhoi.train.policy_export.ship_policy`,
fp16 when the float32 file would exceed 4 MB), where `teamhoi eval` and `teamhoi play` find it
when no --checkpoint is given.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path
from typing import Any

from teamhoi.bench.mover_carry import (
    LARGE,
    PHASE_TERMS,
    SHAPES,
    comparison_markdown,
    model_entries,
    pooled_counts,
    sr_cell,
)

REPO_ROOT = Path(__file__).resolve().parents[2]
FRAME_SIZES = (2, 4, 8)
FRAMES_PER_ROW = 5
MAX_FRAME_BYTES = 1_000_000  # issue 35: the strip in the tree is at most 1 MB
# The grid of TeamHOI's evaluation laid out by condition: (condition, table names, team sizes,
# paper table whose figure goes beside it). Table 3 reports every size 2..8 (normal, heavy);
# Table 4 the large tables' zero-shot 12 and 16.
GRID_SECTIONS: tuple[tuple[str, tuple[str, ...], tuple[int, ...], int], ...] = (
    ("normal", SHAPES, tuple(range(2, 9)), 3),
    ("heavy", tuple(f"heavy_{s}" for s in SHAPES), tuple(range(2, 9)), 3),
    ("large", LARGE, (12, 16), 4),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN_DIR", help="a finished `teamhoi bench mover-carry` folder (its carry.json)")
    parser.add_argument(
        "--out", default=str(REPO_ROOT / "docs" / "results"), help="folder of the artefacts (default docs/results)"
    )
    parser.add_argument("--frames-table", default="square", help="table of the frame strip's episodes")
    parser.add_argument("--episode-length", type=int, default=600, help="steps of the frame strip's episodes")
    parser.add_argument("--seed", type=int, default=0, help="seed of the frame strip's episodes")
    parser.add_argument("--tile", default="320x180", metavar="WxH", help="size of one frame of the strip")
    parser.add_argument(
        "--ship",
        action="store_true",
        help="also copy TeamHOI's final policy to assets/ (teamhoi.train.policy_export.SHIPPED_POLICY), "
        "the policy `teamhoi eval` and `teamhoi play` use without --checkpoint",
    )


def load_bench(run_dir: Path) -> dict[str, Any]:
    """carry.json of a finished bench folder; one clear line when there is none."""
    path = run_dir / "carry.json"
    if not path.is_file():
        raise SystemExit(
            f"teamhoi bench mover-carry-report: {path} not found: RUN_DIR must be a finished "
            "`teamhoi bench mover-carry` folder (carry.json is written at its end)"
        )
    return json.loads(path.read_text())


def final_policy(run_dir: Path, entry: dict[str, Any]) -> Path:
    """The final stage's run folder of a model (carry.json's `final`; a summary written before
    that field existed: TeamHOI's fine-tune folder)."""
    return Path(entry["final"]) if entry.get("final") else run_dir / "mover_finetune"


def _stage_metrics(folder: Path) -> list[dict[str, Any]]:
    path = folder / "metrics.jsonl"
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def stage_folders(run_dir: Path, entry: dict[str, Any]) -> list[tuple[str, Path]]:
    """(stage, run folder) of each stage of a model, in curriculum order."""
    folder = Path(entry.get("folder") or run_dir)
    return [(name, folder / name) for name in entry.get("iterations", {})]


def _slug(label: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", label.lower()).strip("_")


def curves_name(label: str) -> str:
    """PNG name of a model's learning curves: TeamHOI's is mover_carry_curves.png."""
    return "mover_carry_curves.png" if label == "TeamHOI" else f"mover_carry_curves_{_slug(label)}.png"


def _marks(pts: list) -> dict[str, Any]:
    """Markers on a curve of few points (a short stage's single point is otherwise invisible)."""
    return {"marker": "o", "markersize": 3} if len(pts) < 20 else {}


def plot_curves(label: str, stages: list[tuple[str, Path]], out: Path) -> Path:
    """One column per stage: success rate per team size (top) and the phase reward terms
    (bottom, PHASE_TERMS: approach, formation, hands, lift, carry, put-down) against the
    agent-steps of the whole curriculum (each stage continues where the previous ended)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(stages), figsize=(5.0 * len(stages), 6.4), squeeze=False, sharey="row")
    offset = 0.0
    for k, (name, folder) in enumerate(stages):
        recs = _stage_metrics(folder)
        x = [offset + float(r.get("samples", 0)) for r in recs]
        top, bottom = axes[0][k], axes[1][k]
        sizes = sorted({int(key.split("/n")[1]) for r in recs for key in r if key.startswith("success/n")})
        for n in sizes:
            pts = [(xi, r[f"success/n{n}"]) for xi, r in zip(x, recs) if isinstance(r.get(f"success/n{n}"), float)]
            if pts:
                top.plot([p[0] / 1e6 for p in pts], [p[1] for p in pts], label=f"n={n}", lw=1.2, **_marks(pts))
        for term in PHASE_TERMS:
            pts = [(xi, r[f"reward/r_{term}"]) for xi, r in zip(x, recs) if f"reward/r_{term}" in r]
            if pts:
                bottom.plot([p[0] / 1e6 for p in pts], [p[1] for p in pts], label=f"r_{term}", lw=1.0, **_marks(pts))
        top.set_title(f"{label}: {name} ({len(recs)} iterations)", fontsize=10)
        top.set_ylim(-0.02, 1.02)
        bottom.set_ylim(-0.02, 1.02)
        bottom.set_xlabel("agent-steps of the curriculum (millions)")
        if not recs:
            top.text(0.5, 0.5, "no metrics.jsonl", transform=top.transAxes, ha="center")
        if x:
            offset = x[-1]
        for ax, where in (
            (top, {"loc": "upper left"}),
            (bottom, {"loc": "upper center", "bbox_to_anchor": (0.5, -0.2)}),
        ):
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:  # the terms' legend below the axes: the curves fill the top
                ax.legend(fontsize=7, ncol=5 if ax is bottom else 2, **where)
    axes[0][0].set_ylabel("training success rate\n(episodes ended in the iteration)")
    axes[1][0].set_ylabel("mean reward term per agent-step")
    fig.tight_layout()
    path = out / curves_name(label)
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)
    return path


def _tile_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--tile must be WIDTHxHEIGHT, e.g. 320x180; got {text!r}") from None
    if w < 64 or h < 36:
        raise SystemExit(f"--tile must be at least 64x36, got {text!r}")
    return w - w % 2, h - h % 2


def record_episode(policy_path: Path, team_size: int, table: str, episode_length: int, seed: int):
    """One deterministic episode of the policy (mean actions, as `teamhoi play`), recorded:
    the evaluation's own shard path (teamhoi.evaluation.shards)."""
    from teamhoi.evaluation.grid import Cell
    from teamhoi.evaluation.policy import PolicySpec
    from teamhoi.evaluation.shards import EnvChoice, plan_shards, run_shard

    spec = PolicySpec("checkpoint", path=str(policy_path), deterministic=True, seed=seed)
    policy = spec.build()
    cell = Cell(table, team_size)
    (shard,) = plan_shards(1, [cell], 1, 1, seed, {cell: 1})
    env = EnvChoice(policy.stage, policy.body, policy.task_variant, episode_length, 1, policy.body_options)
    result = run_shard(policy, shard, env)
    if result.error:
        raise SystemExit(f"teamhoi bench mover-carry-report: {cell.key}: {result.error}")
    return result.episodes[0].recording


def frame_strip(recordings: list[Any], tile: tuple[int, int], episode_length: int) -> Any:
    """Rows of FRAMES_PER_ROW frames, one row per recording, evenly spaced over its episode;
    each frame captioned with the team size and time, the last with the episode's outcome."""
    import numpy as np

    from teamhoi.evaluation.video import SceneRenderer, draw_caption, draw_outcome, episode_outcome

    w, h = tile
    rows = []
    for rec in recordings:
        ren = SceneRenderer(rec.team_size, rec.table, rec.body, w, h, "follow")
        try:
            T = rec.num_frames
            keep = {int(round(t)) for t in np.linspace(0, T - 1, FRAMES_PER_ROW)}
            frames = []
            for t in range(T):  # every frame, so the follow camera moves as in the video
                img = ren.render(rec.qpos[t], rec.target)
                if t in keep:
                    frames.append(draw_caption(img, [f"n={rec.team_size} | {rec.table} | t={t / rec.fps:.1f} s"]))
            outcome = episode_outcome(rec.metrics, ren.table_height(rec.qpos[-1]), episode_length)
        finally:
            ren.close()
        frames[-1] = draw_outcome(frames[-1], outcome, outcome)
        rows.append(np.concatenate(frames, axis=1))
    return np.concatenate(rows, axis=0)


def save_png(image: Any, path: Path, max_bytes: int = MAX_FRAME_BYTES) -> Path:
    """The image as PNG; with a 256-colour palette when full colour would exceed `max_bytes`."""
    from PIL import Image

    img = Image.fromarray(image)
    img.save(path, optimize=True)
    if path.stat().st_size > max_bytes:
        img.quantize(256).save(path, optimize=True)
    if path.stat().st_size > max_bytes:
        raise SystemExit(
            f"teamhoi bench mover-carry-report: {path} is {path.stat().st_size} bytes, over {max_bytes}; "
            "choose a smaller --tile"
        )
    return path


def _pct(v: float | None) -> str:
    return "n.r." if v is None else f"{v:.1f}"


def grid_markdown(rows: list[dict[str, Any]]) -> str:
    """TeamHOI's evaluated grid by condition and team size (shapes pooled) beside the paper's SR."""
    from teamhoi.evaluation.grid import reported

    out = [
        "| condition | n | this run: SR % [95% CI] (episodes) | d m | carried | paper SR % (humanoid) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for condition, tables, sizes, number in GRID_SECTIONS:
        for n in sizes:
            succ, eps = pooled_counts(rows, n, tables)
            if not eps:
                continue
            sel = [r for r in rows if r["team_size"] == n and r["table"] in tables]
            d = [r["distance_mean"] for r in sel if r["distance_mean"] is not None]
            d_mean = sum(x * r["episodes"] for x, r in zip(d, sel)) / eps if len(d) == len(sel) else math.nan
            carried = sum(r["episodes_with_window"] for r in sel) / eps
            paper = reported(number, "TeamHOI", condition, n).get("success_rate")
            zero = " (zero-shot)" if condition == "large" else ""
            out.append(
                f"| {condition}{zero} | {n} | {sr_cell(rows, n, tables)} | {d_mean:.2f} | {carried:.2f} | "
                f"{_pct(paper)} (Table {number}) |"
            )
    return "\n".join(out) + "\n"


def phases_markdown(phases: dict[str, dict[str, float]]) -> str:
    out = [
        "| stage | " + " | ".join(f"r_{t}" for t in PHASE_TERMS) + " | training success by n |",
        "|" + " --- |" * (len(PHASE_TERMS) + 2),
    ]
    for name, p in phases.items():
        terms = " | ".join("-" if f"reward/r_{t}" not in p else f"{p[f'reward/r_{t}']:.3f}" for t in PHASE_TERMS)
        succ = ", ".join(f"{k.split('/')[1]} {v:.2f}" for k, v in sorted(p.items()) if k.startswith("success/"))
        out.append(f"| {name} | {terms} | {succ or '-'} |")
    return "\n".join(out) + "\n"


def results_markdown(run_dir: Path, doc: dict[str, Any], pictures: dict[str, str]) -> str:
    entries = model_entries(doc)
    teamhoi = entries[0]
    budget = doc.get("budget_agent_steps")
    its = ", ".join(f"{k} {v}" for k, v in teamhoi.get("iterations", {}).items())
    lines = [
        "# The whole task on movers: `teamhoi bench mover-carry` (issue 35)",
        "",
        f"Bench folder `{run_dir}`, seed {doc.get('seed')}, budget {budget} agent-steps per model "
        f"(TeamHOI: {its}), {doc.get('minutes', float('nan')):.1f} minutes in all. Written by "
        f"`teamhoi bench mover-carry-report {run_dir}`.",
        "",
        "The bodies of this run are point-mass **movers** (teamhoi.sim, body `mover`), not the paper's "
        "humanoids: the paper's figures beside ours are its humanoid results (spec 12), a reference for "
        "the shape of the result (one TeamHOI policy for every team size against one CooHOI* model per "
        "size), not the same task.",
        "",
        "## Table 1: success rate, one policy against one model per team size",
        "",
        comparison_markdown(entries),
        "## TeamHOI's evaluated grid (shapes pooled)",
        "",
        "`carried`: share of episodes with a transport window (the table lifted above 0.86 m and moved "
        "0.2 m, spec 10); d: mean final distance to the goal. Per-shape figures and t_coop / |J|: the "
        f"bench's `{run_dir / 'eval_table1' / 'tables.md'}` and `{run_dir / 'eval_grid' / 'tables.md'}`.",
        "",
        grid_markdown(teamhoi["rows"]),
        "## Which phase the training reaches",
        "",
        "Mean reward terms of each stage's last 10 iterations (approach r_pos / r_vel, formation r_form, "
        "hands r_hand / r_contact, lift r_lift, carry r_transport / r_align, put-down r_putdown).",
        "",
    ]
    for e in entries:
        lines += [f"{e['label']}:", "", phases_markdown(e.get("phases", {}))]
    lines += ["## Pictures", ""]
    lines += [f"- {what}: `{name}`" for what, name in pictures.items()]
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    run_dir = Path(args.run)
    doc = load_bench(run_dir)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tile = _tile_size(args.tile)
    entries = model_entries(doc)
    pictures = {}
    for e in entries:
        png = plot_curves(e["label"], stage_folders(run_dir, e), out)
        pictures[f"learning curves per stage, {e['label']}"] = png.name
        print(f"curves: {png}")
    policy = final_policy(run_dir, entries[0])
    recs = [record_episode(policy, n, args.frames_table, args.episode_length, args.seed) for n in FRAME_SIZES]
    strip = save_png(frame_strip(recs, tile, args.episode_length), out / "mover_carry_frames.png")
    pictures["frame strip of the final TeamHOI policy, 2 / 4 / 8 movers (one deterministic episode each)"] = strip.name
    outcomes = ", ".join(f"n={r.team_size} {'success' if r.metrics.get('success') else 'no success'}" for r in recs)
    print(f"frames: {strip} ({strip.stat().st_size} bytes; {outcomes})")
    md = out / "mover_carry.md"
    md.write_text(results_markdown(run_dir, doc, pictures))
    print(f"results: {md}")
    if args.ship:
        from teamhoi.train.policy_export import SHIPPED_POLICY, ship_policy

        shipped = ship_policy(policy, SHIPPED_POLICY.parent)
        print(f"shipped: {shipped} ({shipped.stat().st_size} bytes), found by `teamhoi eval` / `teamhoi play`")
    return 0
