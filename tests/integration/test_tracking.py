"""The optional experiment tracker (teamhoi.train.tracking, issue 37 "Discoverability"):
real MLflow, offline, its store in the test's folder, read back with MLflow's client API."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from mlflow.tracking import MlflowClient  # the [tracking] extra: in the test pins (deploy/requirements-test.lock)

from teamhoi.config import TrainConfig
from teamhoi.train.logging import TrainLogger
from teamhoi.train.tracking import (
    EXPERIMENT,
    RUN_ID_FILE,
    TRACKER_DIR,
    MlflowTracker,
    RunStatus,
    flatten_config,
    open_tracker,
    store_uri,
)

REPO = Path(__file__).resolve().parents[2]


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")


def _train(args, cwd: Path, timeout=240):
    return subprocess.run(
        [sys.executable, "-m", "teamhoi.cli", "train", "--single-process", *args],
        cwd=cwd,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _only_run(client: MlflowClient):
    exp = client.get_experiment_by_name(EXPERIMENT)
    assert exp is not None, [e.name for e in client.search_experiments()]
    runs = client.search_runs([exp.experiment_id])
    assert len(runs) == 1, runs
    return runs[0]


def _cfg(run_dir: Path) -> TrainConfig:
    return TrainConfig(tracker="mlflow", output_dir=str(run_dir)).validate()


def test_smoke_run_logged_to_mlflow(tmp_path):
    if not (REPO / "assets" / "motions" / "far_table_stage1.yaml").exists():
        pytest.skip("built-in motion sets (assets/motions/*.yaml) not present")
    out = tmp_path / "run"
    proc = _train(["--preset", "smoke", "--iterations", "2", "--output", str(out), "--set", "tracker=mlflow"], tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    client = MlflowClient(tracking_uri=store_uri(_cfg(out), out))
    run = _only_run(client)
    assert run.info.status == "FINISHED" and run.info.run_name == "run"
    assert (out / TRACKER_DIR / RUN_ID_FILE).read_text().strip() == run.info.run_id
    params = run.data.params
    written = TrainConfig.from_dict(yaml.safe_load((out / "config.yaml").read_text())).validate()
    assert params == flatten_config(written)  # the whole config, flattened, as the run folder has it
    assert params["ppo.learning_rate"] == str(written.ppo.learning_rate)
    assert params["preset"] == "smoke" and params["iterations"] == "2" and params["tracker"] == "mlflow"
    # every iteration's record: the same keys and values as metrics.jsonl, one step per iteration
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    assert [r["iteration"] for r in records] == [1, 2]
    for key in ("samples", "samples_per_second", "loss/ppo_total_loss"):
        history = client.get_metric_history(run.info.run_id, key)
        assert [m.step for m in sorted(history, key=lambda m: m.step)] == [1, 2], (key, history)
        assert [m.value for m in sorted(history, key=lambda m: m.step)] == [float(r[key]) for r in records]
    logged = set(run.data.metrics)
    expected = {k for r in records for k, v in r.items() if k != "iteration" and isinstance(v, (int, float))}
    assert logged == expected, expected ^ logged
    artifacts = [a.path for a in client.list_artifacts(run.info.run_id)]
    assert artifacts == ["learning_curves.png"], artifacts
    local = client.download_artifacts(run.info.run_id, "learning_curves.png", str(tmp_path))
    assert Path(local).read_bytes() == (out / "learning_curves.png").read_bytes()
    assert not (tmp_path / "mlruns").exists()  # nothing in the working directory: the store is the run's


def test_tracker_off_by_default_writes_nothing_and_loads_no_mlflow(tmp_path):
    if not (REPO / "assets" / "motions" / "far_table_stage1.yaml").exists():
        pytest.skip("built-in motion sets (assets/motions/*.yaml) not present")
    out = tmp_path / "run"
    code = (
        "import sys\n"
        "from teamhoi.cli import main\n"
        "rc = main(sys.argv[1:])\n"
        "print('mlflow loaded:', 'mlflow' in sys.modules)\n"
        "sys.exit(rc)\n"
    )
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            code,
            "train",
            "--single-process",
            "--preset",
            "smoke",
            "--iterations",
            "1",
            "--output",
            str(out),
        ],
        cwd=tmp_path,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "mlflow loaded: False" in proc.stdout
    assert (out / "metrics.jsonl").is_file()
    assert not (out / TRACKER_DIR).exists() and not (tmp_path / "mlruns").exists()
    assert open_tracker(TrainConfig().validate(), out) is None


def test_missing_mlflow_is_one_line_before_anything_is_written(tmp_path):
    out = tmp_path / "run"
    # sys.modules['mlflow'] = None: the interpreter treats mlflow as not installed (find_spec -> None)
    code = "import sys; sys.modules['mlflow'] = None\nfrom teamhoi.cli import main\nsys.exit(main(sys.argv[1:]))\n"
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            code,
            "train",
            "--single-process",
            "--preset",
            "smoke",
            "--iterations",
            "1",
            "--output",
            str(out),
            "--set",
            "tracker=mlflow",
        ],
        cwd=tmp_path,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stdout[-3000:] + proc.stderr[-3000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "train.tracker='mlflow': mlflow not installed" in lines[0] and "pip install 'teamhoi[tracking]'" in lines[0]
    assert not out.exists() and not (tmp_path / "latest").exists()


def test_unknown_tracker_names_the_allowed_values(tmp_path):
    proc = _train(
        ["--preset", "smoke", "--iterations", "1", "--output", str(tmp_path / "run"), "--set", "tracker=wandb"],
        tmp_path,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "tracker: 'wandb' is not allowed; allowed values: 'none', 'mlflow'" in proc.stderr


@pytest.mark.parametrize("how, status", [("interrupted", "KILLED"), ("error", "FAILED"), ("keyboard", "KILLED")])
def test_status_of_a_run_that_did_not_finish(tmp_path, how, status):
    """TrainLogger.close ends the tracker's run as the run ended (the callers close it in `finally`)."""
    run_dir = tmp_path / "run"
    cfg = _cfg(run_dir)
    logger = TrainLogger(run_dir, 5, quiet=True, plot_every_s=0, tracker=open_tracker(cfg, run_dir))
    logger.log_iteration({"iteration": 1, "samples": 10, "success_rate": float("nan")})
    if how == "interrupted":  # a stop after a completed iteration (the first SIGINT): no exception
        logger.close(plot=True, interrupted=True)
    else:
        with pytest.raises(KeyboardInterrupt if how == "keyboard" else RuntimeError):
            try:
                raise KeyboardInterrupt() if how == "keyboard" else RuntimeError("update failed")
            finally:
                logger.close(plot=True)
    client = MlflowClient(tracking_uri=store_uri(cfg, run_dir))
    run = _only_run(client)
    assert run.info.status == status
    assert [a.path for a in client.list_artifacts(run.info.run_id)] == ["learning_curves.png"]
    nan = client.get_metric_history(run.info.run_id, "success_rate")
    assert len(nan) == 1 and nan[0].value != nan[0].value  # NaN kept, as metrics.jsonl has it


def test_resume_continues_the_same_mlflow_run(tmp_path):
    run_dir = tmp_path / "run"
    cfg = _cfg(run_dir)
    first = MlflowTracker(cfg, run_dir, resume=False)
    first.log_iteration({"iteration": 1, "samples": 10})
    first.end(RunStatus.KILLED)
    client = MlflowClient(tracking_uri=store_uri(cfg, run_dir))
    assert client.get_run(first.run_id).info.status == "KILLED"
    again = MlflowTracker(cfg, run_dir, resume=True)
    assert again.run_id == first.run_id
    assert client.get_run(again.run_id).info.status == "RUNNING"
    again.log_iteration({"iteration": 2, "samples": 20})
    again.end(RunStatus.FINISHED)
    run = _only_run(client)
    assert run.info.status == "FINISHED"
    assert sorted(m.step for m in client.get_metric_history(run.info.run_id, "samples")) == [1, 2]


def _signal_after(cmd: list[str], cwd: Path, after_line: str, sig: int) -> tuple[int, str]:
    """Run `cmd`, send `sig` once a line starts with `after_line`; (exit code, output).
    (tests/integration/test_runs_are_kept.py checks the console and the checkpoints of this.)"""
    p = subprocess.Popen(
        cmd,
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(_env(), PYTHONUNBUFFERED="1"),
        start_new_session=True,
    )
    lines = []
    try:
        for line in p.stdout:  # a line never seen: the run's 1000 iterations end it (the asserts fail)
            lines.append(line)
            if line.startswith(after_line):
                break
        p.send_signal(sig)
        rest, _ = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
    return p.returncode, "".join(lines) + rest


def test_ctrl_c_is_killed_and_resume_continues_the_mlflow_run(tmp_path):
    if not (REPO / "assets" / "motions" / "far_table_stage1.yaml").exists():
        pytest.skip("built-in motion sets (assets/motions/*.yaml) not present")
    cmd = [
        sys.executable,
        "-m",
        "teamhoi.cli",
        "train",
        "--single-process",
        "--preset",
        "smoke",
        "--iterations",
        "1000",
        "--output",
        "run",
        "--set",
        "checkpoint_interval=0",
        "--set",
        "tracker=mlflow",
    ]
    code, out = _signal_after(cmd, tmp_path, "1/1000 ", signal.SIGINT)  # the console's first row
    assert code == 130, out[-3000:]
    run_dir = tmp_path / "run"
    client = MlflowClient(tracking_uri=store_uri(_cfg(run_dir), run_dir))
    run = _only_run(client)
    assert run.info.status == "KILLED"
    done = len((run_dir / "metrics.jsonl").read_text().splitlines())
    assert sorted(m.step for m in client.get_metric_history(run.info.run_id, "samples")) == list(range(1, done + 1))
    assert [a.path for a in client.list_artifacts(run.info.run_id)] == ["learning_curves.png"]
    code, out = _signal_after(cmd + ["--resume"], tmp_path, f"{done + 1}/1000 ", signal.SIGTERM)
    assert code == 143, out[-3000:]
    again = _only_run(client)  # the same MLflow run, continued
    assert again.info.run_id == run.info.run_id and again.info.status == "KILLED"
    steps = sorted(m.step for m in client.get_metric_history(run.info.run_id, "samples"))
    assert steps[:done] == list(range(1, done + 1)) and steps[-1] > done
