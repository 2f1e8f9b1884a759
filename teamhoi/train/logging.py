"""Training logs: progress bar, one line per iteration, metrics files and learning curves.

- Console: a rich progress bar (only when stdout is a terminal, so piped output stays plain
  text) and one fixed-column row per iteration with the headline figures
  (`teamhoi.train.console`: iteration, agent-steps, elapsed, ETA, rate, SR, return, episode
  length, fall rate per team size), the same in every training mode.
- `metrics.jsonl`: every metric of every iteration (one JSON object per line), appended and
  flushed each iteration so a crashed run keeps its history; on resume the file is
  truncated to the checkpoint's iteration so curves do not double up.
- `metrics.csv`: the same records as a table (union of keys), written by `close()`.
- `learning_curves.png`: matplotlib plots of the main curves (`learning_curves_figure`), rewritten
  (atomically) at most every `plot_every_s` seconds during the run and once more by `close()`.
  The success-rate and fall-rate panels are always there (every mode logs the same episode
  statistics); a series of few points gets a marker per point, so a one-point series shows.
- `events.out.tfevents.*`: the same scalars as metrics.jsonl for TensorBoard (step =
  iteration; `tensorboard --logdir runs` shows every run folder), flushed each iteration;
  on resume the events after the checkpoint's iteration are purged.
- an experiment tracker when the run has one (`train.tracker`, teamhoi.train.tracking):
  the same records, the curves' PNG at the end and how the run ended.

Metric names: `reward/<term>` (mean per agent-step of each spec-5 term), `reward/style`,
`reward/task`, `reward/combined`, `disc/agent_accuracy_full`, `disc/demo_accuracy_masked`, ... (the
discriminator learner's stats), `return/n<k>`, `episode_length/n<k>`, `success/n<k>`, `fall_rate/n<k>`, `episodes/n<k>`, `success_rate`,
`samples_per_second`, `iteration`, `samples`.
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from teamhoi.train.console import ConsoleTable
from teamhoi.train.tracking import ExperimentTracker, RunStatus


class TrainLogger:
    def __init__(
        self,
        run_dir: str | Path,
        total_iterations: int,
        start_iteration: int = 0,
        quiet: bool = False,
        plot_every_s: float = 60.0,
        team_sizes: list[int] | None = None,
        config: dict[str, Any] | None = None,
        tracker: ExperimentTracker | None = None,
    ):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.jsonl_path = self.run_dir / "metrics.jsonl"
        self.csv_path = self.run_dir / "metrics.csv"
        self.plot_path = self.run_dir / "learning_curves.png"
        self.total = total_iterations
        self.quiet = quiet
        self.tracker = tracker
        self._truncate_history(start_iteration)
        self._fh = open(self.jsonl_path, "a")
        # deferred: torch: heavy, loaded only where this runs (the module imports without it)
        from torch.utils.tensorboard import SummaryWriter

        self._tb = SummaryWriter(str(self.run_dir), purge_step=start_iteration + 1 if start_iteration else None)
        if config is not None:
            write_tensorboard_config(self._tb, config)
        self.plot_every_s = plot_every_s
        self._last_plot = time.monotonic()
        # What the periodic plot draws, in memory and thinned (`_thin_plot_points`): the plot
        # no longer re-reads the whole metrics.jsonl every plot_every_s (issue 36: O(run
        # length) every minute, in the launcher's loop); read once here (a resumed run).
        self._plot_points: list[dict[str, Any]] = (
            [_plot_point(r) for r in self.records()] if plot_every_s and self.jsonl_path.exists() else []
        )
        self._plot_points = _thin_plot_points(self._plot_points)
        self._t0 = time.perf_counter()
        # The headline figures in fixed columns (teamhoi.train.console); every metric goes to the files.
        self._console = ConsoleTable(total_iterations, start_iteration, list(team_sizes) if team_sizes else None)
        self._progress = None
        self._task = None
        if sys.stdout.isatty() and not quiet:
            self._progress = Progress(
                TextColumn("train"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TextColumn("ETA"),
                TimeRemainingColumn(),
                transient=True,
            )
            self._progress.start()
            self._task = self._progress.add_task("train", total=total_iterations, completed=start_iteration)

    def _truncate_history(self, start_iteration: int) -> None:
        """Keep only records of iterations <= start_iteration (resume continues after them)."""
        if not self.jsonl_path.exists():
            return
        keep = []
        with open(self.jsonl_path) as fh:
            for line in fh:
                line = line.strip()
                if not line:
                    continue
                rec = json.loads(line)
                if int(rec.get("iteration", 0)) <= start_iteration:
                    keep.append(line)
        with open(self.jsonl_path, "w") as fh:
            fh.write("".join(k + "\n" for k in keep))

    def print(self, text: str) -> None:
        if self._progress is not None:
            self._progress.console.print(text, markup=False, highlight=False)
        else:
            print(text, flush=True)

    def log_iteration(self, metrics: dict[str, Any]) -> None:
        clean = {
            k: (float(v) if hasattr(v, "__float__") and not isinstance(v, (int, bool)) else v)
            for k, v in metrics.items()
        }
        self._fh.write(json.dumps(clean, allow_nan=True) + "\n")
        self._fh.flush()
        step = int(clean.get("iteration", 0))
        for k, v in clean.items():
            if k != "iteration" and isinstance(v, (int, float)) and not isinstance(v, bool):
                self._tb.add_scalar(k, float(v), step)
        self._tb.flush()
        if self.tracker is not None:
            self.tracker.log_iteration(clean)
        if self.plot_every_s:
            self._plot_points = _thin_plot_points(self._plot_points + [_plot_point(clean)])
        if self.plot_every_s and time.monotonic() - self._last_plot >= self.plot_every_s:
            self._last_plot = time.monotonic()
            plot_learning_curves(self._plot_points, self.plot_path)
        if not self.quiet:
            for line in self._console.lines(clean, time.perf_counter() - self._t0):
                self.print(line)
        if self._progress is not None:
            self._progress.update(self._task, completed=int(clean.get("iteration", 0)))

    # ------------------------------------------------------------------ end of run
    def records(self) -> list[dict[str, Any]]:
        with open(self.jsonl_path) as fh:
            return [json.loads(line) for line in fh if line.strip()]

    def close(self, plot: bool = True, interrupted: bool = False) -> None:
        """Write the end-of-run files; `interrupted`: the run was stopped by a signal (the
        tracker's status: KILLED, else FAILED when an exception is on its way out, else FINISHED)."""
        if self._progress is not None:
            self._progress.stop()
            self._progress = None
        self._fh.close()
        self._tb.close()
        try:
            self._write_files(plot)
        finally:
            if self.tracker is not None:
                self._end_tracker(interrupted)

    def _end_tracker(self, interrupted: bool) -> None:
        pending = sys.exc_info()[1]  # close() runs in the callers' `finally`: an error on its way out
        if interrupted or isinstance(pending, KeyboardInterrupt):
            status = RunStatus.KILLED
        else:
            status = RunStatus.FAILED if pending is not None else RunStatus.FINISHED
        if self.plot_path.is_file():
            self.tracker.log_artifact(self.plot_path)
        self.tracker.end(status)

    def _write_files(self, plot: bool) -> None:
        recs = self.records()
        if not recs:
            return
        keys: list[str] = []
        for r in recs:
            keys += [k for k in r if k not in keys]
        with open(self.csv_path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            for r in recs:
                w.writerow(r)
        if plot:
            plot_learning_curves(recs, self.plot_path)


# The scalars TensorBoard's HParams tab shows beside each run's hyperparameters.
HPARAM_METRICS = ("success_rate", "reward/task", "reward/style", "samples_per_second")


def flat_config(config: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """`{"ppo": {"horizon": 32}}` -> `{"ppo.horizon": 32}`; lists and None as text (TensorBoard's
    hyperparameters are numbers, booleans or strings)."""
    out: dict[str, Any] = {}
    for k, v in config.items():
        if isinstance(v, dict):
            out.update(flat_config(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v if isinstance(v, (bool, int, float, str)) else str(v)
    return out


def write_tensorboard_config(writer, config: dict[str, Any]) -> None:
    """The run's configuration in its event file: every key as a hyperparameter (the HParams
    tab, against the HPARAM_METRICS scalars of the same run) and the whole as YAML text."""
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    from torch.utils.tensorboard.summary import hparams

    for summary in hparams(flat_config(config), {k: 0.0 for k in HPARAM_METRICS}):
        writer.file_writer.add_summary(summary)
    writer.add_text("config", "```yaml\n" + yaml.safe_dump(config, sort_keys=False) + "```", 0)
    writer.flush()


# (panel title, which metric keys it draws, y range or None). Every family is drawn when the
# run has one of its keys, except ALWAYS_SHOWN: success and fall rate, the figures a user
# reads first, have their panel from the first iteration on (empty with a note until an
# episode has ended, which a short single-process run may never see).
_FAMILIES: tuple[tuple[str, Callable[[str], bool], tuple[float, float] | None], ...] = (
    ("success rate", lambda k: k == "success_rate" or k.startswith("success/n"), (-0.03, 1.03)),
    ("fall rate per team size", lambda k: k.startswith("fall_rate/n"), (-0.03, 1.03)),
    # reward/r_<term> only: the totals (reward/task, reward/style, ...) have their own panel
    ("task reward terms", lambda k: k.startswith("reward/r_"), None),
    ("rewards", lambda k: k in ("reward/task", "reward/style", "reward/combined"), None),
    ("return per team size", lambda k: k.startswith("return/n"), None),
    ("episode length per team size", lambda k: k.startswith("episode_length/n"), None),
    ("episodes ended per team size", lambda k: k.startswith("episodes/n"), None),
    ("end-of-episode r_form per team size", lambda k: k.startswith("final_r_form/n"), None),
    ("discriminator accuracy", lambda k: k.startswith("disc/") and "accuracy" in k, (-0.03, 1.03)),
    ("losses", lambda k: k.startswith("loss/"), None),
    ("samples per second", lambda k: k == "samples_per_second", None),
    # select_best_window (teamhoi.train.selection): the window's score and the best so far.
    ("snapshot selection: training-window score", lambda k: k in ("selection/score", "selection/best_score"), None),
)
ALWAYS_SHOWN = ("success rate", "fall rate per team size")
# A series with at most this many points is drawn with a marker on every point: a line needs
# two points, so without markers a one-point series (a short run, or a team size whose first
# episode just ended) would be invisible.
MARKER_POINTS = 60


def learning_curves_figure(records: list[dict[str, Any]], title: str = ""):
    """The matplotlib Figure of `plot_learning_curves` (module docstring): one panel per metric
    family, x = agent samples (or iteration), every panel over the run's whole x range."""
    # deferred: matplotlib: heavy, loaded only where this runs (the module imports without it)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = sorted({k for r in records for k in r})
    panels = [(name, [k for k in keys if pred(k)], ylim) for name, pred, ylim in _FAMILIES]
    panels = [(n, ks, ylim) for n, ks, ylim in panels if ks or n in ALWAYS_SHOWN]
    cols = 3
    rows = max(1, math.ceil(len(panels) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.6 * rows), squeeze=False)
    x_key = "samples" if records and all("samples" in r for r in records) else "iteration"
    run_x = [r[x_key] for r in records if isinstance(r.get(x_key), (int, float))]
    for ax, (name, ks, ylim) in zip(axes.flat, panels):
        drawn = 0
        for k in ks:
            pts = [
                (r[x_key], r[k])
                for r in records
                if x_key in r and isinstance(r.get(k), (int, float)) and not _isnan(r[k])
            ]
            if not pts:
                continue
            xs, ys = zip(*pts)
            # the pooled success rate in black, dashed: visible over the per-team-size lines it averages
            style = (
                dict(color="k", linestyle="--", label="all team sizes")
                if k == "success_rate"
                else dict(label=k.split("/", 1)[-1])
            )
            ax.plot(xs, ys, linewidth=1.2, marker="o" if len(pts) <= MARKER_POINTS else None, markersize=3.5, **style)
            drawn += 1
        ax.set_title(name, fontsize=10)
        ax.set_xlabel(f"agent {x_key}" if x_key == "samples" else x_key, fontsize=8)
        if run_x:  # one x range for all panels (empty ones too): comparable at a glance
            pad = 0.03 * (max(run_x) - min(run_x)) or max(1.0, 0.05 * abs(max(run_x)))
            ax.set_xlim(min(run_x) - pad, max(run_x) + pad)
        if ylim is not None:
            ax.set_ylim(*ylim)
        if not drawn:
            ax.text(
                0.5,
                0.5,
                "no episode has ended yet" if name in ALWAYS_SHOWN else "no finite values yet",
                transform=ax.transAxes,
                ha="center",
                va="center",
                fontsize=9,
                color="0.4",
            )
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        if drawn > 1 or (drawn == 1 and name in ALWAYS_SHOWN):
            ax.legend(fontsize=6, ncol=2)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


PLOT_POINTS = 2048  # records the periodic plot keeps (thinned by halves beyond twice that)


def _plot_point(record: dict[str, Any]) -> dict[str, Any]:
    """The entries of a metrics record that the learning-curve panels draw (`_FAMILIES`)."""
    return {
        k: v for k, v in record.items() if k in ("iteration", "samples") or any(pred(k) for _, pred, _ in _FAMILIES)
    }


def _thin_plot_points(points: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """At most 2 x PLOT_POINTS points: beyond, every other one is dropped (the newest kept),
    so a run of any length plots from bounded memory at an even density over the run."""
    if len(points) <= 2 * PLOT_POINTS:
        return points
    return points[:-1][::2] + points[-1:]


def plot_learning_curves(records: list[dict[str, Any]], path: str | Path, title: str = "") -> Path:
    """Write `learning_curves_figure(records, title)` to `path` (PNG), atomically."""
    # deferred: matplotlib: heavy, loaded only where this runs (the module imports without it)
    import matplotlib.pyplot as plt

    fig = learning_curves_figure(records, title)
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)  # atomic: a viewer refreshing the PNG during the run never reads half a file
    return path


def _isnan(v: Any) -> bool:
    return isinstance(v, float) and math.isnan(v)
