"""One checkpoint schema and one run-folder layout for every mode (teamhoi.train.checkpoint,
teamhoi.train.checkpoint_index, issue 34 item 2), and the checkpoints and layouts written
before them still load and resume.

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


def test_schema_1_checkpoints_load_in_the_current_schema(v1_runs):
    trainer = ckpt.load_newest(v1_runs / "trainer", "policy")[1]
    learner = ckpt.load_newest(v1_runs / "service", "policy")[1]
    disc = ckpt.load_newest(v1_runs / "service", "discriminator")[1]
    for state, kind in ((trainer, "policy"), (learner, "policy"), (disc, "discriminator")):
        assert (state["schema"], state["schema_version"], state["kind"]) == ("teamhoi-checkpoint", 3, kind)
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

    state = ckpt.load_newest(v1_runs / "trainer", "policy", with_discriminators=True)[1]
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
    assert path == v1_runs / "resumed" / "policy" / "ckpt_00000002.pt"
    again = ckpt.load_checkpoint(path)
    assert again["schema_version"] == ckpt.SCHEMA_VERSION and again["kind"] == "policy"
    assert again["counters"] == {"updates": 2, "samples": metrics["samples"]} and "discriminators" not in again
    disc = ckpt.load_checkpoint(v1_runs / "resumed" / "discriminator" / "ckpt_00000002.pt")
    assert disc["kind"] == "discriminator" and disc["discriminators"]["discriminator_version"] == 2


def test_schema_1_service_checkpoints_restore_the_components(v1_runs):
    from teamhoi.train.callbacks import build_callbacks
    from teamhoi.train.core import DiscriminatorLearning, PolicyLearning, RunShape, build_learners

    learner_state = ckpt.load_newest(v1_runs / "service", "policy")[1]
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


def test_the_version_1_index_of_an_earlier_layout_is_read_in_this_layouts_kinds(v1_runs):
    """The fixture's index files are version 1 (kinds trainer / learner / discriminator); a
    trainer's one file at the run root holds policy and discriminators, so it is both."""
    service = run_index(v1_runs / "service")
    assert service.kinds == ["policy", "discriminator"] and service.written_by_trainer() is False
    assert ckpt.newest_checkpoint(v1_runs / "service").path == v1_runs / "service" / "learner" / "ckpt_00000001.pt"
    assert service.newest("discriminator").path == v1_runs / "service" / "discriminator" / "ckpt_00000001.pt"
    trainer = run_index(v1_runs / "trainer")
    root_file = v1_runs / "trainer" / "ckpt_00000001.pt"
    assert trainer.newest("policy").path == trainer.newest("discriminator").path == root_file
    assert trainer.written_by_trainer() is True


def test_every_kind_is_written_in_the_one_schema_into_its_folder(tmp_path):
    run = tmp_path / "run"
    for kind in ckpt.KINDS:
        state = ckpt.checkpoint_state(kind, {"seed": 0}, {"updates": 3, "samples": 12}, {"x": torch.ones(2)})
        ckpt.save_checkpoint(run, 3, state, kind=kind)
        back = ckpt.load_checkpoint(run / kind / ckpt.checkpoint_name(3))
        assert (back["schema_version"], back["kind"], back["counters"]) == (3, kind, {"updates": 3, "samples": 12})
        assert set(back) == {"schema", "schema_version", "kind", "config", "counters", "x", "iteration", "rng"}
    assert run_index(run).kinds == ["policy", "discriminator"]
    with pytest.raises(
        ValueError, match=r"checkpoint kind must be one of \['policy', 'discriminator'\], got 'trainer'"
    ):
        ckpt.checkpoint_state("trainer", {}, {}, {})


def test_a_newer_schema_is_refused_in_one_line(tmp_path):
    ckpt.atomic_torch_save(
        {"iteration": 1, "schema": "teamhoi-checkpoint", "schema_version": 99}, tmp_path / "ckpt_00000001.pt"
    )
    with pytest.raises(ckpt.CheckpointError) as e:
        ckpt.load_checkpoint(tmp_path / "ckpt_00000001.pt")
    assert "checkpoint schema 99: this teamhoi reads schemas 1..3" in str(e.value) and "\n" not in str(e.value)


def test_the_components_roll_an_update_back_through_their_state_dicts(v1_runs):
    """What the services do with an update that left a weight non-finite: restore the
    snapshot taken before it (`PolicyLearning` / `DiscriminatorLearning`, the components the
    trainer core hosts too), buffers kept as they are."""
    from teamhoi.train.single_process import SingleProcessTrainer

    state = ckpt.load_newest(v1_runs / "trainer", "policy")[1]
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


@pytest.mark.parametrize("source", ["service", "service/learner/ckpt_00000001.pt", "trainer"])
def test_init_from_takes_policy_and_discriminators_from_any_layout(v1_runs, source):
    """A run folder (the newest of each kind) or one policy checkpoint file (the
    discriminators of its iteration in its run folder), in the earlier layouts too."""
    from teamhoi.train.init_from import load_init_source, source_folder

    src = load_init_source(v1_runs / source)
    disc = ckpt.load_checkpoint(
        v1_runs / ("trainer/ckpt_00000001.pt" if source == "trainer" else "service/discriminator/ckpt_00000001.pt")
    )
    assert src.iteration == 1 and {"model", "optimizer"} <= src.learner.keys()
    assert src.discriminators is not None
    for k, v in disc["discriminators"]["model"].items():
        assert torch.equal(src.discriminators["model"][k], v), k
    assert (" + " in src.description) == (source != "trainer")  # an earlier trainer's one file holds both
    assert source_folder(v1_runs / source) == (v1_runs / source.split("/")[0]).resolve()
