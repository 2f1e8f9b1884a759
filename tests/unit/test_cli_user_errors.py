"""Issue 37, "one line per user mistake": each mistake a user can make with `teamhoi train`
(and a checkpoint given to `teamhoi eval`) is reported in one line naming the input and what
is expected, exit 2, before anything is written or started; `--debug` shows the traceback.

Every case runs the real command line (`teamhoi.cli.main`) in an empty working folder and
asserts the message, the exit code, and that the folder is still empty afterwards (no run
folder, no config.yaml). The service-mode cases (--local) would start Ray, Redis and the
services if the check came late: that they return 2 with the folder empty shows it did not.
"""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import pytest
import torch

from teamhoi.cli import main
from teamhoi.sim.tables import TABLES_DIR
from teamhoi.train.checkpoint import atomic_torch_save


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def _one_line_error(capsys, argv: list[str], root: Path) -> str:
    """Run the CLI; assert exit 2, one stderr line, no traceback, nothing new under root."""
    before = _files(root)
    code = main(argv)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert lines[0].startswith(f"teamhoi {argv[0]}: error: "), lines[0]
    assert _files(root) == before, f"written: {sorted(_files(root) - before)}"
    return lines[0]


@pytest.fixture
def cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _checkpoint(path: Path) -> Path:
    """A small file in the form of a training checkpoint (a torch.save zip of a dict)."""
    atomic_torch_save({"iteration": 1, "config": {}, "learner": {"model": {"w": torch.zeros(64, 64)}}}, path)
    return path


SP = ["train", "--single-process", "--preset", "smoke", "--output", "runs/new"]


def test_missing_init_from(cwd, capsys):
    line = _one_line_error(capsys, SP + ["--init-from", "runs/nope"], cwd)
    assert "--init-from 'runs/nope': no such file or folder; expected a run folder or a ckpt_*.pt file" in line


def test_init_from_folder_without_checkpoints(cwd, capsys):
    (cwd / "runs/empty").mkdir(parents=True)
    line = _one_line_error(capsys, SP + ["--init-from", "runs/empty"], cwd)
    assert "--init-from runs/empty: no training checkpoint there; expected a run folder (policy/ckpt_*.pt" in line


def test_missing_config_file(cwd, capsys):
    line = _one_line_error(capsys, SP + ["--config", "nope.yaml"], cwd)
    assert "--config 'nope.yaml': no such file; expected a YAML file of config overrides" in line


def test_malformed_yaml_names_the_line(cwd, capsys):
    (cwd / "bad.yaml").write_text("ppo:\n  learning_rate: 1e-4\n  horizon: [8\n")
    line = _one_line_error(capsys, SP + ["--config", "bad.yaml"], cwd)
    assert "--config 'bad.yaml': not valid YAML at line 4, column 1: expected ',' or ']'" in line


def test_yaml_of_the_wrong_shape(cwd, capsys):
    (cwd / "list.yaml").write_text("- 1\n- 2\n")
    line = _one_line_error(capsys, SP + ["--config", "list.yaml"], cwd)
    assert "list.yaml: expected a mapping of sections, got list" in line


def test_resume_of_a_missing_folder(cwd, capsys):
    line = _one_line_error(capsys, SP[:-1] + ["runs/nope", "--resume"], cwd)
    assert "--resume: the run folder 'runs/nope' (--output) does not exist" in line


def test_resume_of_a_folder_without_checkpoints(cwd, capsys):
    (cwd / "runs/started").mkdir(parents=True)
    (cwd / "runs/started/config.yaml").write_text("preset: smoke\n")
    line = _one_line_error(capsys, SP[:-1] + ["runs/started", "--resume"], cwd)
    assert "--resume: 'runs/started' holds no checkpoint (policy/ckpt_*.pt, or an earlier layout's ckpt_*.pt" in line


def test_resume_where_no_checkpoint_loads(cwd, capsys):
    run = cwd / "runs/broken"
    run.mkdir(parents=True)
    data = _checkpoint(cwd / "whole.pt").read_bytes()
    (run / "ckpt_00000002.pt").write_bytes(data[:100])
    (run / "ckpt_00000004.pt").write_bytes(b"")
    line = _one_line_error(capsys, SP[:-1] + ["runs/broken", "--resume"], cwd)
    assert "--resume: none of the 2 checkpoint(s) in 'runs/broken' loads; the newest: checkpoint " in line
    assert "ckpt_00000004.pt': the file is empty" in line


@pytest.mark.parametrize(
    "damage, fragment",
    [
        ("truncated", "truncated (a zip archive without its end"),
        ("empty", "the file is empty"),
        ("pickle", "not a torch checkpoint (torch.save writes a zip archive; this file starts with b'\\x80"),
        ("foreign_torch", "holds a dict with keys ['weight'], not a teamhoi training checkpoint"),
        ("no_learner", "not a TeamHOI training checkpoint (keys ['config', 'counters', 'iteration', 'kind', 'schema'"),
    ],
)
def test_unreadable_init_from_checkpoint(cwd, capsys, damage, fragment):
    path = cwd / "src" / "ckpt_00000001.pt"
    path.parent.mkdir()
    if damage == "truncated":
        data = _checkpoint(cwd / "whole.pt").read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "pickle":
        path.write_bytes(pickle.dumps({101: "not torch"}))
    elif damage == "foreign_torch":
        torch.save({"weight": torch.zeros(3)}, path)
    else:
        torch.save({"iteration": 3, "config": {}}, path)
    line = _one_line_error(capsys, SP + ["--init-from", "src"], cwd)
    assert fragment in line and "src/ckpt_00000001.pt" in line


def test_init_from_a_network_that_does_not_fit_before_the_services_start(cwd, capsys):
    """--local: the learner service would load the source in its own process after Ray and
    Redis started; the mismatch is found first, on a network built from the config."""
    _checkpoint(cwd / "ckpt_00000001.pt")  # an actor-critic of one 64x64 tensor 'w'
    argv = ["train", "--local", "--preset", "smoke", "--output", "runs/new", "--init-from", "ckpt_00000001.pt"]
    line = _one_line_error(capsys, argv, cwd)
    assert "--init-from: actor-critic tensor '" in line and "is missing in the source" in line


def test_eval_of_a_truncated_checkpoint(cwd, capsys):
    data = _checkpoint(cwd / "whole.pt").read_bytes()
    (cwd / "cut.pt").write_bytes(data[:1000])
    before = _files(cwd)
    assert main(["eval", "--checkpoint", "cut.pt", "--team-sizes", "2", "--episodes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "checkpoint 'cut.pt': truncated" in err and _files(cwd) == before


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA GPU")
def test_cuda_without_a_gpu(cwd, capsys):
    line = _one_line_error(capsys, SP + ["--device", "cuda"], cwd)
    assert "--device cuda: torch sees no CUDA GPU on this machine" in line and "allowed here: cpu, or auto" in line


@pytest.mark.parametrize(
    "sizes, fragment",
    [
        ("a;b", "--actor-team-sizes 'a;b': not integers; expected one comma list of team sizes per actor"),
        ("1;3", "actor 1 team sizes [3] must be distinct and a non-empty subset of envs.team_sizes [1, 2]"),
        ("1;1", "no actor holds team sizes [2] of envs.team_sizes [1, 2]"),
    ],
)
def test_bad_actor_team_sizes_before_ray_starts(cwd, capsys, sizes, fragment):
    argv = [
        "train",
        "--local",
        "--preset",
        "smoke",
        "--output",
        "runs/new",
        "--num-actors",
        "2",
        "--actor-team-sizes",
        sizes,
    ]
    assert fragment in _one_line_error(capsys, argv, cwd)


def test_cluster_without_redis_or_secret(cwd, capsys, monkeypatch):
    for name in ("TEAMHOI_REDIS_URL", "TEAMHOI_AUTH_TOKEN", "TEAMHOI_AUTH_TOKEN_FILE"):
        monkeypatch.delenv(name, raising=False)
    argv = ["train", "--cluster", "--preset", "smoke", "--output", "runs/new"]
    assert "--cluster needs a Redis: pass --redis-url or set $TEAMHOI_REDIS_URL" in _one_line_error(capsys, argv, cwd)
    argv += ["--redis-url", "redis://127.0.0.1:1/0"]
    assert "--cluster needs the launcher's token: set $TEAMHOI_AUTH_TOKEN_FILE" in _one_line_error(capsys, argv, cwd)


def test_local_without_redis_server_on_path(cwd, capsys, monkeypatch):
    monkeypatch.setenv("PATH", str(cwd))  # nothing on it
    monkeypatch.delenv("TEAMHOI_REDIS_URL", raising=False)
    argv = ["train", "--local", "--preset", "smoke", "--output", "runs/new"]
    line = _one_line_error(capsys, argv, cwd)
    assert "'redis-server' not found on PATH; install redis-server (scripts/setup.sh does) or pass --redis-url" in line


def test_output_that_is_a_file(cwd, capsys):
    (cwd / "notes.txt").write_text("mine\n")
    line = _one_line_error(capsys, SP[:-1] + ["notes.txt"], cwd)
    assert "--output 'notes.txt': is a file; expected a run folder" in line
    assert (cwd / "notes.txt").read_text() == "mine\n"


def test_motion_set_naming_a_missing_clip_before_the_services_start(cwd, capsys):
    (cwd / "far.yaml").write_text("motions:\n  - file: walk.npz\n    weight: 1.0\n")
    argv = ["train", "--local", "--preset", "smoke", "--output", "runs/new", "--set", f"amp.far_motions={cwd}/far.yaml"]
    line = _one_line_error(capsys, argv, cwd)
    assert f"amp.far_motions: '{cwd}/far.yaml' motions[0].file names '{cwd}/walk.npz', which does not exist" in line


def test_motion_set_with_a_broken_clip(cwd, capsys):
    (cwd / "walk.npz").write_bytes(b"not an npz")
    (cwd / "far.yaml").write_text("motions:\n  - file: walk.npz\n    weight: 1.0\n")
    argv = SP + ["--set", f"amp.far_motions={cwd}/far.yaml"]
    assert "motions[0].file" in _one_line_error(capsys, argv, cwd)


def _table_file(folder: Path, name: str, **changes) -> Path:
    lines = []
    for line in (TABLES_DIR / "square.yaml").read_text().splitlines():
        key = line.split(":", 1)[0]
        if key == "name":
            line = f"name: {name}"
        elif key in changes:
            line = f"{key}: {changes[key]}"
        lines.append(line)
    path = folder / f"{name}.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_table_file_with_negative_mass(cwd, capsys):
    (cwd / "tables").mkdir()
    _table_file(cwd / "tables", "desk", top_mass=-3.0)
    line = _one_line_error(capsys, SP + ["--set", "envs.tables=[tables/desk.yaml]"], cwd)
    assert f"envs.tables[0]: {cwd}/tables/desk.yaml: table 'desk': top_mass must be > 0, got -3.0" in line


@pytest.mark.parametrize(
    "table, fragment",
    [
        ("tables/nope.yaml", "table file '{cwd}/tables/nope.yaml' does not exist"),
        ("sqare", "envs.tables[0]: 'sqare' is not allowed; did you mean square? allowed values"),
    ],
)
def test_unknown_tables(cwd, capsys, table, fragment):
    line = _one_line_error(capsys, SP + ["--set", f"envs.tables=[{table}]"], cwd)
    assert fragment.format(cwd=cwd) in line


def test_unknown_set_key_and_preset_say_did_you_mean(cwd, capsys):
    line = _one_line_error(capsys, SP + ["--set", "ppo.learnig_rate=1e-3"], cwd)
    assert "unknown config key 'ppo.learnig_rate'; did you mean ppo.learning_rate" in line
    assert len(line) < 300  # not the ~100 valid keys
    line = _one_line_error(capsys, ["train", "--single-process", "--preset", "stage_1"], cwd)
    assert "--preset: unknown preset 'stage_1'; did you mean stage1" in line
    line = _one_line_error(capsys, SP + ["--preset-scale", "smok"], cwd)
    assert "--preset-scale: unknown preset 'smok'; did you mean smoke?" in line


def test_debug_shows_the_traceback(cwd):
    from teamhoi.errors import UserError

    with pytest.raises(UserError, match="--init-from 'nope'"):
        main(SP + ["--init-from", "nope", "--debug"])
    with pytest.raises(UserError, match="--init-from 'nope'"):
        main(["--debug"] + SP + ["--init-from", "nope"])


def test_a_table_file_by_path_trains_like_an_asset(cwd):
    """The positive side of table files: a copy of `square` under another name and folder
    builds the same environments (the config records its absolute path)."""
    import numpy as np

    from teamhoi.config import load_config
    from teamhoi.task.env import CarryEnv

    (cwd / "mine").mkdir()
    path = _table_file(cwd / "mine", "my_square")
    cfg = load_config("smoke", overrides=["envs.tables=[mine/my_square.yaml]"])
    assert cfg.envs.tables == [str(path)]
    a = CarryEnv(cfg.envs.env_config(2, cfg.envs.tables[0], 2, 0))
    b = CarryEnv(cfg.envs.env_config(2, "square", 2, 0))
    assert a.table.name == "my_square" and a.table.top_mass == b.table.top_mass
    assert np.array_equal(a.reset().obs.proprio, b.reset().obs.proprio)
    shutil.rmtree(cwd / "mine")


def test_resume_of_a_compose_run_is_refused_with_what_to_do(cwd, capsys, monkeypatch):
    """docs/reliability.md: `--resume` on a compose run's launcher (services of their own,
    TEAMHOI_EXTERNAL_SERVICES) is refused before anything starts, saying how the services
    resume and what to do instead (issue 38)."""
    monkeypatch.setenv("TEAMHOI_EXTERNAL_SERVICES", "1")
    line = _one_line_error(
        capsys, ["train", "--cluster", "--resume", "--preset", "smoke", "--output", "runs/cluster"], cwd
    )
    assert "resume by themselves" in line and "start a new one" in line
