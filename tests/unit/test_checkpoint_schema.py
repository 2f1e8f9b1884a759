"""One checkpoint schema for every kind (teamhoi.train.checkpoint, issue 34 item 2), and the
checkpoints written before it still load.

`tests/fixtures/v1_runs.tar.gz` holds run folders written by the schema-1 writers (the
trainer's, the learner service's and the discriminator service's own, see
tests/fixtures/make_v1_checkpoints.py): a trainer run (`trainer/ckpt_00000001.pt`) and a
service run (`service/learner/`, `service/discriminator/`), each with its checkpoints.json.
"""

from __future__ import annotations

import tarfile
from pathlib import Path

import pytest
import torch

from teamhoi.config import TrainConfig
from teamhoi.train import checkpoint as ckpt
from teamhoi.train.checkpoint_index import run_index

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "v1_runs.tar.gz"


@pytest.fixture(scope="module")
def v1_runs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("v1_runs")
    with tarfile.open(FIXTURE) as tar:
        tar.extractall(root, filter="data")
    return root


def _config(state) -> TrainConfig:
    cfg = TrainConfig.from_dict(state["config"])
    cfg.torch_threads = 1
    return cfg


def test_schema_1_checkpoints_load_as_schema_2(v1_runs):
    trainer = ckpt.load_newest(v1_runs / "trainer", "trainer")[1]
    learner = ckpt.load_newest(v1_runs / "service", "learner")[1]
    disc = ckpt.load_newest(v1_runs / "service", "discriminator")[1]
    for state, kind in ((trainer, "trainer"), (learner, "learner"), (disc, "discriminator")):
        assert (state["schema"], state["schema_version"], state["kind"]) == ("teamhoi-checkpoint", 2, kind)
        assert state["iteration"] == 1 and state["counters"]["updates"] == 1, kind
    # the trainer's `samples` and the discriminator's `round` moved into the counters
    assert "samples" not in trainer and trainer["counters"]["samples"] > 0
    assert "round" not in disc and disc["counters"]["round"] == 1
    # the same part names in every kind
    assert trainer["learner"].keys() == learner["learner"].keys()
    assert trainer["discriminators"].keys() == disc["discriminators"].keys()
    weights, which = ckpt.evaluation_weights(learner)
    assert which == "last" and all(torch.equal(v, trainer["learner"]["model"][k]) for k, v in weights.items())


def test_schema_1_trainer_checkpoint_resumes(v1_runs):
    from teamhoi.train.single_process import SingleProcessTrainer

    state = ckpt.load_newest(v1_runs / "trainer", "trainer")[1]
    cfg = _config(state)
    cfg.output_dir = str(v1_runs / "resumed")
    cfg.iterations = 2
    trainer = SingleProcessTrainer(cfg)
    trainer.load_state_dict(state)
    assert (trainer.iteration_count, trainer.policy_version, trainer.discriminator_version) == (1, 1, 1)
    assert trainer.samples == state["counters"]["samples"]
    metrics = trainer.iteration()
    assert metrics["iteration"] == 2 and metrics["samples"] > state["counters"]["samples"]
    path = trainer.save(v1_runs / "resumed")
    again = ckpt.load_checkpoint(path)
    assert again["schema_version"] == ckpt.SCHEMA_VERSION and again["kind"] == "trainer"
    assert again["counters"] == {"updates": 2, "samples": metrics["samples"]}


def test_schema_1_service_checkpoints_restore_the_components(v1_runs):
    from teamhoi.train.callbacks import build_callbacks
    from teamhoi.train.core import DiscriminatorLearning, PolicyLearning, RunShape, build_learners

    learner_state = ckpt.load_newest(v1_runs / "service", "learner")[1]
    disc_state = ckpt.load_newest(v1_runs / "service", "discriminator")[1]
    cfg = _config(learner_state)
    shape = RunShape.probe(cfg)
    ppo, disc = build_learners(cfg, shape, "cpu")
    policy = PolicyLearning(ppo, build_callbacks(cfg, shape.selection_groups))
    policy.load_state_dict(learner_state)
    DiscriminatorLearning(disc).load_state_dict(disc_state)
    assert (ppo.policy_version, disc.discriminator_version) == (1, 1)
    for k, v in learner_state["learner"]["model"].items():
        assert torch.equal(ppo.model.state_dict()[k], v), k


def test_index_of_a_schema_1_run_is_read_as_written(v1_runs):
    index = run_index(v1_runs / "service")
    assert index.kinds == ["learner", "discriminator"]
    assert index.newest("learner").path == v1_runs / "service" / "learner" / "ckpt_00000001.pt"
    assert run_index(v1_runs / "trainer").newest("trainer").path.name == "ckpt_00000001.pt"


def test_every_kind_is_written_in_the_one_schema(tmp_path):
    run = tmp_path / "run"
    for kind, folder in (("trainer", run), ("learner", run / "learner"), ("discriminator", run / "discriminator")):
        state = ckpt.checkpoint_state(kind, {"seed": 0}, {"updates": 3, "samples": 12}, {"x": torch.ones(2)})
        ckpt.save_checkpoint(folder, 3, state, kind=kind)
        back = ckpt.load_checkpoint(folder / ckpt.checkpoint_name(3))
        assert (back["schema_version"], back["kind"], back["counters"]) == (2, kind, {"updates": 3, "samples": 12})
        assert set(back) == {"schema", "schema_version", "kind", "config", "counters", "x", "iteration", "rng"}
    assert run_index(run).kinds == ["trainer", "learner", "discriminator"]


def test_a_newer_schema_is_refused_in_one_line(tmp_path):
    ckpt.atomic_torch_save(
        {"iteration": 1, "schema": "teamhoi-checkpoint", "schema_version": 99}, tmp_path / "ckpt_00000001.pt"
    )
    with pytest.raises(ckpt.CheckpointError) as e:
        ckpt.load_checkpoint(tmp_path / "ckpt_00000001.pt")
    assert "checkpoint schema 99: this teamhoi reads schemas 1..2" in str(e.value) and "\n" not in str(e.value)


def test_the_components_roll_an_update_back_through_their_state_dicts(v1_runs):
    """What the services do with an update that left a weight non-finite: restore the
    snapshot taken before it (`PolicyLearning` / `DiscriminatorLearning`, the components the
    trainer core hosts too), buffers kept as they are."""
    from teamhoi.train.single_process import SingleProcessTrainer

    state = ckpt.load_newest(v1_runs / "trainer", "trainer")[1]
    cfg = _config(state)
    cfg.output_dir = str(v1_runs / "rollback")
    trainer = SingleProcessTrainer(cfg)
    trainer.load_state_dict(state)
    core = trainer.core
    snaps = core.policy.snapshot(), core.discriminator.snapshot()
    assert "replay" not in snaps[1]["discriminators"]  # the buffers are data, not rolled back
    result = trainer.sampler.collect()
    core.learn(result)
    moved = [
        k for k, v in core.learner.model.state_dict().items() if not torch.equal(v, snaps[0]["learner"]["model"][k])
    ]
    assert moved
    replay_after = core.disc.replay.state_dict()
    core.policy.restore(snaps[0])
    core.discriminator.restore(snaps[1])
    for k, v in core.learner.model.state_dict().items():
        assert torch.equal(v, snaps[0]["learner"]["model"][k]), k
    for k, v in core.disc.model.state_dict().items():
        assert torch.equal(v, snaps[1]["discriminators"]["model"][k]), k
    assert (core.learner.policy_version, core.disc.discriminator_version) == (1, 1)
    assert torch.equal(core.disc.replay.state_dict()["data"], replay_after["data"])
