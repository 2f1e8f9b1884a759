"""An optional experiment tracker: the run logged to MLflow (`train.tracker: mlflow`), off by default.

What a run sends when the tracker is on (the same figures the run folder holds, so the tracker
is a view of the run, never the only copy):

- params: every key of the run's config, flattened (`ppo.learning_rate`, `envs.team_sizes`, ...);
- metrics: every iteration's scalar record, the one `TrainLogger` appends to metrics.jsonl
  (step = iteration), so every training mode sends the same series;
- artifact: `learning_curves.png` at the end of the run;
- status: FINISHED, KILLED (Ctrl-C / SIGTERM) or FAILED (an error), as MLflow's UI shows runs.

The store is `train.tracker_uri`, any MLflow tracking URI; by default the run's own SQLite
store, `<run>/mlflow/mlflow.db` with the artifacts in `<run>/mlflow/artifacts` (read it with
MLflow's client API, or browse it with `mlflow ui --backend-store-uri sqlite:///<run>/mlflow/mlflow.db`
of the full `mlflow` package: mlflow-skinny has no UI), so nothing leaves the machine unless the
user names a server. SQLite, not a `file:` store: MLflow 3 refuses a file store
unless MLFLOW_ALLOW_FILE_STORE=true (maintenance mode). The MLflow run's id is kept in
`<run>/mlflow/run_id`, so `--resume` continues the same MLflow run (the metrics of the
iterations after the checkpoint are logged again at the same steps: MLflow keeps both values).

MLflow (`mlflow-skinny` with SQLAlchemy and Alembic for the SQLite store,
`pip install 'teamhoi[tracking]'`) is a heavy optional dependency (about 30 packages): it is
imported only when the tracker is on, in `MlflowTracker`.
"""

from __future__ import annotations

import enum
import importlib.util
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

from teamhoi.config import TrainConfig
from teamhoi.schema import ConfigError

# The MLflow experiment every TeamHOI run is filed under; the run's name is its folder's name.
EXPERIMENT = "teamhoi"
# The run folder's MLflow folder: the default store, its artifacts, and the MLflow run's id.
TRACKER_DIR = "mlflow"
RUN_ID_FILE = "run_id"
# What `train.tracker=mlflow` imports: MLflow, and for a SQLite store (the default) SQLAlchemy
# and Alembic, which mlflow-skinny leaves out.
_REQUIRED = ("mlflow", "sqlalchemy", "alembic")
INSTALL_HINT = "pip install 'teamhoi[tracking]'"


class RunStatus(enum.Enum):
    """How a run ended, in MLflow's terms (mlflow.entities.RunStatus names)."""

    FINISHED = "FINISHED"
    KILLED = "KILLED"
    FAILED = "FAILED"


class ExperimentTracker(Protocol):
    """What TrainLogger calls: one record per iteration, files at the end, how the run ended."""

    def log_iteration(self, record: Mapping[str, Any]) -> None: ...

    def log_artifact(self, path: Path) -> None: ...

    def end(self, status: RunStatus) -> None: ...


def flatten_config(cfg: TrainConfig) -> dict[str, str]:
    """The run's config as flat `section.key` -> string params (lists and None as written)."""
    out: dict[str, str] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, Mapping):
            for k, v in value.items():
                walk(f"{prefix}{k}." if isinstance(v, Mapping) else f"{prefix}{k}", v)
        else:
            out[prefix] = str(value)

    walk("", cfg.to_dict())
    return out


def store_uri(cfg: TrainConfig, run_dir: Path) -> str:
    """`train.tracker_uri`, or the run's own SQLite store when it is null (module docstring)."""
    if cfg.tracker_uri is not None:
        return cfg.tracker_uri
    return "sqlite:///" + str((Path(run_dir) / TRACKER_DIR / "mlflow.db").resolve())


def require_tracker(cfg: TrainConfig) -> None:
    """Before anything starts: ConfigError in one line when the configured tracker's packages are
    missing (found without importing them, so a run with the tracker off never loads MLflow)."""
    if cfg.tracker != "mlflow":
        return
    missing = [name for name in _REQUIRED if importlib.util.find_spec(name) is None]
    if missing:
        raise ConfigError(
            f"train.tracker='mlflow': {', '.join(missing)} not installed; install the tracker with "
            f"{INSTALL_HINT}, or set tracker=none"
        )


class MlflowTracker:
    """One TeamHOI run as one MLflow run, through MlflowClient (not the fluent API: no process-
    global active run, so a library caller's own MLflow run is left alone)."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, resume: bool):
        # Imported here, not at module top: mlflow is optional and heavy (module docstring).
        # deferred: mlflow: heavy, loaded only where this runs (the module imports without it)
        from mlflow.entities import Metric, Param
        from mlflow.tracking import MlflowClient

        self._metric = Metric
        self._param = Param
        self.run_dir = Path(run_dir)
        folder = self.run_dir / TRACKER_DIR
        folder.mkdir(parents=True, exist_ok=True)
        self.uri = store_uri(cfg, self.run_dir)
        self.client = MlflowClient(tracking_uri=self.uri)
        id_file = folder / RUN_ID_FILE
        if resume and id_file.is_file():
            self.run_id = id_file.read_text().strip()
            self.client.update_run(self.run_id, status="RUNNING")
            return
        experiment = self.client.get_experiment_by_name(EXPERIMENT)
        if experiment is not None:
            experiment_id = experiment.experiment_id
        else:  # the run's own store keeps its artifacts beside it (MLflow's default: ./mlruns of the cwd)
            location = (folder / "artifacts").resolve().as_uri() if cfg.tracker_uri is None else None
            experiment_id = self.client.create_experiment(EXPERIMENT, artifact_location=location)
        run = self.client.create_run(
            experiment_id,
            run_name=self.run_dir.name,
            tags={"teamhoi.preset": cfg.preset, "teamhoi.run_dir": str(self.run_dir.resolve())},
        )
        self.run_id = run.info.run_id
        id_file.write_text(self.run_id + "\n")
        params = [self._param(k, v) for k, v in flatten_config(cfg).items()]
        self.client.log_batch(self.run_id, params=params)  # the client splits it into MLflow's batch limits

    def log_iteration(self, record: Mapping[str, Any]) -> None:
        step = int(record.get("iteration", 0))
        now = int(time.time() * 1000)
        metrics = [
            self._metric(k, float(v), now, step)
            for k, v in record.items()
            if k != "iteration" and isinstance(v, (int, float)) and not isinstance(v, bool)
        ]
        if metrics:
            self.client.log_batch(self.run_id, metrics=metrics)

    def log_artifact(self, path: Path) -> None:
        self.client.log_artifact(self.run_id, str(path))

    def end(self, status: RunStatus) -> None:
        self.client.set_terminated(self.run_id, status=status.value)


def open_tracker(cfg: TrainConfig, run_dir: str | Path, resume: bool = False) -> ExperimentTracker | None:
    """The tracker `train.tracker` names for the run in `run_dir`, or None when it is off."""
    if cfg.tracker == "none":
        return None
    require_tracker(cfg)
    return MlflowTracker(cfg, Path(run_dir), resume)
