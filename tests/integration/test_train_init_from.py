"""`--init-from`, `--curriculum paper`, `policy.safetensors` and weights-only loading
(issue 23; spec 9: each stage starts from the previous stage's checkpoint)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from teamhoi.config import load_config

REPO = Path(__file__).resolve().parents[2]


def _train(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "teamhoi.cli", "train", "--single-process", *args]
    out = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def smoke_runs(tmp_path_factory):
    """The acceptance commands: smoke for 2 iterations, then smoke --init-from runs/smoke."""
    cwd = tmp_path_factory.mktemp("initfrom")
    first = _train("--preset", "smoke", "--iterations", "2", cwd=cwd)
    second = _train("--preset", "smoke", "--init-from", "runs/smoke", "--iterations", "2", cwd=cwd)
    return cwd, first, second


def test_second_run_starts_from_the_first_runs_final_weights(smoke_runs):
    from teamhoi.train.checkpoint import load_checkpoint, load_newest
    from teamhoi.train.init_from import state_digest

    cwd, first, second = smoke_runs
    assert (
        "init-from: runs/smoke/policy/ckpt_00000002.pt + runs/smoke/discriminator/ckpt_00000002.pt (iteration 2, "
        "preset smoke): took actor, critic"
    ) in second.stdout
    assert second.stdout.strip().splitlines()[-1].startswith("done: iterations=2")
    # The source folder is kept intact; the new run has its own.
    assert "runs/smoke holds the source run; this run writes to runs/smoke-init1" in second.stdout
    final = load_newest(cwd / "runs/smoke", with_discriminators=True)[1]
    assert final["iteration"] == 2
    record = json.loads((cwd / "runs/smoke-init1/init_from.json").read_text())
    assert record["source_iteration"] == 2
    assert record["start_weights_sha256"] == state_digest(final["learner"]["model"])
    assert record["start_discriminators_sha256"] == state_digest(final["discriminators"]["model"])
    # ... and the second run moved on from there (its counters restarted at 0).
    later = load_checkpoint(cwd / "runs/smoke-init1/policy/ckpt_00000002.pt")
    assert later["iteration"] == 2 and later["learner"]["policy_version"] == 2
    assert state_digest(later["learner"]["model"]) != record["start_weights_sha256"]


def test_init_takes_weights_optimiser_normalisers_discriminators_and_buffers(smoke_runs):
    from teamhoi.train.checkpoint import load_newest
    from teamhoi.train.init_from import init_learners, load_init_source
    from teamhoi.train.single_process import SingleProcessTrainer

    cwd, _, _ = smoke_runs
    src = load_newest(cwd / "runs/smoke", with_discriminators=True)[1]
    # Another padding maximum and team sizes than the source: no tensor changes (spec 7).
    cfg = load_config(
        "smoke", overrides=["envs.team_sizes=[2,3]", "network.max_team_size=4", f"train.output_dir={cwd / 'other'}"]
    )
    trainer = SingleProcessTrainer(cfg)
    init_learners(trainer.learner, trainer.disc, load_init_source(cwd / "runs/smoke"), cfg)
    trainer.sync_sampler()
    for k, v in src["learner"]["model"].items():
        assert torch.equal(trainer.learner.model.state_dict()[k], v), k
        assert torch.equal(trainer.sampler.policy.state_dict()[k], v), k
    opt = trainer.learner.optimizer.state_dict()["state"]
    for i, s in src["learner"]["optimizer"]["state"].items():
        assert torch.equal(opt[i]["exp_avg"], s["exp_avg"])
    for k, v in src["discriminators"]["model"].items():
        assert torch.equal(trainer.disc.model.state_dict()[k], v), k
    # The reference's stage change: an empty agent replay (issue 33), unless asked for it.
    assert len(trainer.disc.replay) == 0
    cfg.init_from_buffers = True
    again = SingleProcessTrainer(cfg)
    init_learners(again.learner, again.disc, load_init_source(cwd / "runs/smoke"), cfg)
    assert len(again.disc.replay) == src["discriminators"]["replay"]["size"] > 0
    assert trainer.iteration_count == 0 and trainer.learner.policy_version == 0


def test_each_stage_explores_with_its_own_log_std(smoke_runs):
    """Spec 7's std is fixed, not learned: a stage that sets another `network.log_std` explores
    with it from its first step (teamhoi.config MOVER_STAGE_LOG_STD), everything else taken."""
    from teamhoi.train.checkpoint import load_newest
    from teamhoi.train.init_from import init_learners, load_init_source
    from teamhoi.train.single_process import SingleProcessTrainer

    cwd, _, _ = smoke_runs
    src = load_newest(cwd / "runs/smoke", with_discriminators=True)[1]["learner"]["model"]
    cfg = load_config("smoke", overrides=["network.log_std=-2.0", f"train.output_dir={cwd / 'narrow'}"])
    trainer = SingleProcessTrainer(cfg)
    record = init_learners(trainer.learner, trainer.disc, load_init_source(cwd / "runs/smoke"), cfg)
    trainer.sync_sampler()
    assert float(src["action_log_std"]) != -2.0
    assert trainer.learner.model.log_std == -2.0 and trainer.sampler.policy.log_std == -2.0
    assert any(t.startswith("action log-std (this run's network.log_std -2") for t in record["not_taken"])
    for k, v in src.items():
        if k != "action_log_std":
            assert torch.equal(trainer.learner.model.state_dict()[k], v), k


def test_incompatible_network_fails_with_one_line_naming_the_tensor(smoke_runs):
    cwd, _, _ = smoke_runs
    cmd = [
        sys.executable,
        "-m",
        "teamhoi.cli",
        "train",
        "--single-process",
        "--preset",
        "smoke",
        "--init-from",
        "runs/smoke",
        "--set",
        "network.ffn_dim=32",
        "--output",
        "runs/wider",
    ]
    out = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=600)
    assert out.returncode == 2
    errors = [line for line in out.stderr.splitlines() if "teamhoi train: error:" in line]
    assert len(errors) == 1 and "Traceback" not in out.stderr
    assert (
        "actor-critic tensor 'actor.backbone.blocks.0.ffn.0.weight' has shape (64, 64) in the source but (32, 64)"
        in errors[0]
    )


def test_policy_safetensors_is_the_actor_and_eval_accepts_it(smoke_runs):
    from safetensors.torch import load_file

    from teamhoi.evaluation.policy import CheckpointPolicy
    from teamhoi.train.checkpoint import load_checkpoint

    cwd, _, _ = smoke_runs
    run = cwd / "runs/smoke"
    tensors = load_file(str(run / "policy.safetensors"))
    meta = json.loads((run / "policy.json").read_text())
    model = load_checkpoint(run / "policy/ckpt_00000002.pt")["learner"]["model"]
    assert set(tensors) == {k for k in model if k.startswith(("actor.", "obs_normalizer.")) or k == "action_log_std"}
    for k, v in tensors.items():
        assert torch.equal(v, model[k]), k
    assert meta["iteration"] == 2 and meta["network_config"]["max_team_size"] == 2 and meta["stage"] == "stage1"
    a = CheckpointPolicy(run / "policy/ckpt_00000002.pt", deterministic=True)
    b = CheckpointPolicy(run / "policy.safetensors", deterministic=True)
    from teamhoi.task.env import CarryEnv, EnvConfig

    env = CarryEnv(EnvConfig(team_size=2, table="square", stage="stage1", num_envs=2))
    obs = env.reset().obs
    assert np.array_equal(a.group_actions([(obs, 2)])[0], b.group_actions([(obs, 2)])[0])


def test_checkpoints_load_weights_only(tmp_path):
    from teamhoi.train.checkpoint import CheckpointError, atomic_torch_save, load_checkpoint

    class Payload:  # any class outside the allow-list
        def __reduce__(self):
            return (print, ("unpickled!",))

    atomic_torch_save({"config": {}, "evil": Payload()}, tmp_path / "ckpt_00000001.pt")
    with pytest.raises(CheckpointError, match="UnpicklingError: Weights only load failed"):
        load_checkpoint(tmp_path / "ckpt_00000001.pt")


def test_curriculum_chains_the_stages_and_resumes_the_interrupted_one(tmp_path):
    from teamhoi.train.curriculum import completed_iterations, plan

    out = _train(
        "--curriculum",
        "paper",
        "--preset-scale",
        "smoke",
        "--iterations-per-stage",
        "1,2,1",
        "--set",
        "checkpoint_interval=1",
        "--output",
        str(tmp_path / "cur"),
        cwd=tmp_path,
    )
    lines = out.stdout.strip().splitlines()
    assert lines[-1].startswith("done: iterations=1 ")  # the last stage's done line ends it
    for stage, prev in (("stage2", "stage1"), ("finetune", "stage2")):
        record = json.loads((tmp_path / "cur" / stage / "init_from.json").read_text())
        assert f"cur/{prev}/policy/ckpt_" in record["source"]
    assert [completed_iterations(tmp_path / "cur" / s) for s in ("stage1", "stage2", "finetune")] == [1, 2, 1]
    assert (
        plan(
            "paper", str(tmp_path / "cur"), ["checkpoint_interval=1"], iterations=[1, 2, 1], scale="smoke", resume=True
        )
        == []
    )
    # Interrupt stage 2 after its first iteration: resume continues it, then runs fine-tune afresh.
    (tmp_path / "cur/stage2/policy/ckpt_00000002.pt").unlink()
    assert completed_iterations(tmp_path / "cur/stage2") == 1
    stages = plan(
        "paper", str(tmp_path / "cur"), ["checkpoint_interval=1"], iterations=[1, 2, 1], scale="smoke", resume=True
    )
    assert [(s.name, s.resume) for s in stages] == [("stage2", True), ("finetune", False)]
    assert stages[1].cfg.init_from == str(tmp_path / "cur" / "stage2")
    out = _train(
        "--curriculum",
        "paper",
        "--preset-scale",
        "smoke",
        "--iterations-per-stage",
        "1,2,1",
        "--set",
        "checkpoint_interval=1",
        "--output",
        str(tmp_path / "cur"),
        "--resume",
        cwd=tmp_path,
    )
    assert "resumed from iteration 1" in out.stdout and "stage stage1" not in out.stdout
    assert completed_iterations(tmp_path / "cur/stage2") == 2
