"""Issue 37, "a console worth reading": fixed columns, '-' (never NaN) for a figure an
iteration lacks, elapsed / ETA / rate, fall rate per team size; the full statistics in the
files only; the run's config as TensorBoard hyperparameters."""

from __future__ import annotations

import json

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import plugin_data_pb2

from teamhoi.train.console import HEADER_EVERY, ConsoleTable, clock, si
from teamhoi.train.logging import TrainLogger, flat_config


def _first_update(i: int) -> dict:
    """An iteration before any episode ended: NaN discriminator stats, no episode figures."""
    return {
        "iteration": i,
        "samples": 48 * i,
        "samples_per_second": 81.6,
        "disc/agent_accuracy_full": float("nan"),
        "reward/task": 0.31,
        "loss/ppo_total_loss": 5.1,
        "ppo/samples_per_team_size/n1": 16.0,
    }


def _with_episodes(i: int) -> dict:
    return {
        **_first_update(i),
        "return/n1": 12.0,
        "episode_length/n1": 20.0,
        "episodes/n1": 2.0,
        "fall_rate/n1": 1.0,
        "return/n2": 4.0,
        "episode_length/n2": 30.0,
        "episodes/n2": 6.0,
        "fall_rate/n2": 0.5,
        "success_rate": 0.125,
    }


def _cells(line: str) -> list[str]:
    return line.split()


def test_rows_have_fixed_columns_and_dashes_not_nan():
    table = ConsoleTable(total_iterations=1000, team_sizes=[1, 2])
    first = table.lines(_first_update(1), elapsed_s=2.0)
    later = table.lines(_with_episodes(10), elapsed_s=20.0)
    header, row1, row10 = first[0], first[1], later[0]
    assert len(later) == 1  # the header once, not per row
    assert _cells(header) == [
        "iter",
        "agent-steps",
        "elapsed",
        "ETA",
        "steps/s",
        "SR",
        "return",
        "ep-len",
        "fall",
        "n1",
        "fall",
        "n2",
    ]
    assert "nan" not in (row1 + row10).lower()
    # Before any episode ended: every episode figure is '-'.
    assert _cells(row1) == ["1/1000", "48", "0:00:02", "0:33:18", "82", "-", "-", "-", "-", "-"]
    # Return and length weighted by episodes over team sizes: (2*12 + 6*4) / 8 = 6, (2*20 + 6*30) / 8 = 27.5.
    assert _cells(row10) == ["10/1000", "480", "0:00:20", "0:33:00", "82", "12.5%", "6", "27.5", "100.0%", "50.0%"]
    # Every column ends at the same place in the header and the rows (right-aligned cells).
    ends = lambda line: [i + len(tok) for i, tok in _positions(line)]  # noqa: E731
    assert ends(row1)[1:] == ends(header)[1:3] + ends(header)[3:8] + [ends(header)[9], ends(header)[11]]
    assert ends(row10)[1:] == ends(row1)[1:]


def _positions(line: str):
    i = 0
    for tok in line.split():
        i = line.index(tok, i)
        yield i, tok
        i += len(tok)


def test_header_repeats_and_team_sizes_come_from_the_first_record_when_not_given():
    table = ConsoleTable(total_iterations=100)
    out = [table.lines(_with_episodes(i), 1.0 * i) for i in range(1, HEADER_EVERY + 2)]
    assert table.team_sizes == [1, 2]
    assert [len(o) for o in out] == [2] + [1] * (HEADER_EVERY - 1) + [2]


def test_resumed_run_eta_counts_this_process_only():
    table = ConsoleTable(total_iterations=200, start_iteration=100, team_sizes=[1])
    row = table.row(_first_update(110), elapsed_s=10.0)  # 10 iterations in 10 s, 90 left
    assert _cells(row)[3] == "0:01:30"


def test_number_formats():
    assert [si(v) for v in (None, 48, 1234, 2.5e6, 3e9)] == ["-", "48", "1.23k", "2.5M", "3G"]
    assert [clock(s) for s in (None, 59.4, 3725, 90061)] == ["-", "0:00:59", "1:02:05", "1d 01:01:01"]


def test_train_logger_prints_the_table_and_keeps_every_statistic_in_the_files(tmp_path, capsys):
    cfg = {"preset": "smoke", "seed": 3, "ppo": {"learning_rate": 1e-4, "horizon": 8}, "envs": {"team_sizes": [1, 2]}}
    log = TrainLogger(tmp_path, 2, plot_every_s=0, team_sizes=[1, 2], config=cfg)
    log.log_iteration(_first_update(1))
    log.log_iteration(_with_episodes(2))
    log.close(plot=False)
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 3 and out[0].split()[:2] == ["iter", "agent-steps"]
    assert "reward/task" not in "\n".join(out) and "nan" not in "\n".join(out).lower()
    recs = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert recs[1]["loss/ppo_total_loss"] == 5.1 and recs[1]["fall_rate/n2"] == 0.5  # the files keep everything
    # TensorBoard: the config as hyperparameters (HParams plugin) and as text.
    ea = EventAccumulator(str(tmp_path))
    ea.Reload()
    content = ea.PluginTagToContent("hparams")
    ssi = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"]).session_start_info
    hp = {k: (v.number_value if v.HasField("number_value") else v.string_value) for k, v in ssi.hparams.items()}
    assert hp == {**flat_config(cfg), "envs.team_sizes": "[1, 2]"}
    assert hp["ppo.learning_rate"] == 1e-4 and hp["preset"] == "smoke"
    assert "config" in {t.split("/")[0] for t in ea.Tags()["tensors"]}
