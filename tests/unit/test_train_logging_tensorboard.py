"""TrainLogger writes TensorBoard event files beside metrics.jsonl (the same scalars) and
refreshes learning_curves.png during the run, not only at its end."""

from __future__ import annotations

import json

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from teamhoi.train.logging import TrainLogger


def _records(n):
    return [
        {
            "iteration": i,
            "samples": 100 * i,
            "reward/task": 0.1 * i,
            "return/n2": 2.0 + i,
            "samples_per_second": 50.0,
            "note": "text",
        }
        for i in range(1, n + 1)
    ]


def test_event_files_hold_the_scalars_of_metrics_jsonl(tmp_path):
    log = TrainLogger(tmp_path, 3, quiet=True, plot_every_s=0)
    for rec in _records(3):
        log.log_iteration(rec)
    assert list(tmp_path.glob("events.out.tfevents.*")), "no event file beside metrics.jsonl"
    ea = EventAccumulator(str(tmp_path))
    ea.Reload()  # while the run goes on: flushed each iteration
    jsonl = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    for key in ("samples", "reward/task", "return/n2", "samples_per_second"):
        assert [(e.step, round(e.value, 5)) for e in ea.Scalars(key)] == [
            (r["iteration"], round(r[key], 5)) for r in jsonl
        ], key
    assert "note" not in ea.Tags()["scalars"] and "iteration" not in ea.Tags()["scalars"]
    log.close(plot=False)


def test_learning_curves_png_is_refreshed_during_the_run(tmp_path):
    log = TrainLogger(tmp_path, 3, quiet=True, plot_every_s=1e-6)
    log.log_iteration(_records(1)[0])
    png = tmp_path / "learning_curves.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    first = png.stat().st_mtime_ns
    log.log_iteration(_records(2)[1])
    assert png.stat().st_mtime_ns >= first and not list(tmp_path.glob("*.tmp.png"))
    log.close(plot=False)


def test_resume_purges_events_after_the_checkpoint(tmp_path):
    log = TrainLogger(tmp_path, 4, quiet=True, plot_every_s=0)
    for rec in _records(4):
        log.log_iteration(rec)
    log.close(plot=False)
    log = TrainLogger(tmp_path, 4, start_iteration=2, quiet=True, plot_every_s=0)
    rec = _records(3)[2]
    rec["reward/task"] = 9.0
    log.log_iteration(rec)
    log.close(plot=False)
    ea = EventAccumulator(str(tmp_path))
    ea.Reload()
    assert [(e.step, e.value) for e in ea.Scalars("reward/task")][-1] == (3, 9.0)
    assert max(e.step for e in ea.Scalars("reward/task")) == 3


def _panel_titles(fig):
    return [ax.get_title() for ax in fig.axes if ax.axison]


def test_success_and_fall_rate_panels_are_there_before_any_episode_ended():
    """A short single-process run may end before its first episode does: the success and fall
    rate panels are drawn anyway (empty, with a note), over the run's x range."""
    import matplotlib.pyplot as plt

    from teamhoi.train.logging import learning_curves_figure

    fig = learning_curves_figure(_records(2))
    titles = _panel_titles(fig)
    assert titles[:2] == ["success rate", "fall rate per team size"], titles
    for ax in fig.axes[:2]:
        assert not ax.get_lines() and "no episode has ended yet" in [t.get_text() for t in ax.texts]
        assert ax.get_ylim()[0] < 0.0 < 1.0 < ax.get_ylim()[1] < 1.1  # a rate's own range
        assert ax.get_xlim()[0] < 100 and ax.get_xlim()[1] > 200  # the run's samples 100 .. 200
    assert "return per team size" in titles and "fall rate per team size" in titles
    plt.close(fig)


def test_one_point_series_are_drawn_with_markers_and_rates_per_team_size():
    import matplotlib.pyplot as plt

    from teamhoi.train.logging import MARKER_POINTS, learning_curves_figure

    recs = _records(3)
    recs[-1] |= {
        "success/n2": 0.5,
        "success/n3": 0.25,
        "success_rate": 0.4,
        "fall_rate/n2": 0.5,
        "fall_rate/n3": 0.75,
        "episodes/n2": 4.0,
        "episodes/n3": 4.0,
        "reward/r_form": 0.3,
    }
    fig = learning_curves_figure(recs)
    axes = {ax.get_title(): ax for ax in fig.axes if ax.axison}
    success = {ln.get_label(): ln for ln in axes["success rate"].get_lines()}
    assert set(success) == {"n2", "n3", "all team sizes"} and success["all team sizes"].get_linestyle() == "--"
    assert list(success["n3"].get_ydata()) == [0.25] and success["n3"].get_marker() == "o"
    assert sorted(ln.get_label() for ln in axes["fall rate per team size"].get_lines()) == ["n2", "n3"]
    assert [ln.get_label() for ln in axes["episodes ended per team size"].get_lines()] == ["n2", "n3"]
    # the task reward terms panel holds the r_<term> series, not the totals
    assert [ln.get_label() for ln in axes["task reward terms"].get_lines()] == ["r_form"]
    assert "task" in [ln.get_label() for ln in axes["rewards"].get_lines()]
    plt.close(fig)
    long_run = [{"iteration": i, "samples": i, "reward/task": 1.0} for i in range(MARKER_POINTS + 1)]
    fig = learning_curves_figure(long_run)
    line = next(ax for ax in fig.axes if ax.get_title() == "rewards").get_lines()[0]
    assert line.get_marker() in (None, "None", "") and len(line.get_xdata()) == MARKER_POINTS + 1
    plt.close(fig)
