"""Bit-exact resume (issue #4 part 5): N iterations straight == N/2 + checkpoint + resume + N/2.

Runs the real single-process trainer (real CarryEnv / MuJoCo, real PPO and, for the
humanoid, real discriminators) on a tiny config; the resumed trainer is built from scratch
after the global RNGs were deliberately disturbed, so only the checkpoint can make it agree.
Every parameter / buffer of the actor-critic and the discriminators, the optimiser state and
the last iteration's rewards must be identical, not just close.
"""

from __future__ import annotations

import json
import random

import numpy as np
import pytest
import torch
from tiny_settings import TINY_AMP, TINY_TRAINER

from teamhoi import config as C
from teamhoi.train import checkpoint as ckpt

TINY = ["envs.team_sizes=[1,3]", *TINY_TRAINER]


# Team-correlated exploration noise, and a learning rate that changes every iteration.
SCHEDULED_TEAM_NOISE = [
    "shaping.team_noise_correlation=0.5",
    "ppo.learning_rate_schedule=linear",
    "ppo.learning_rate_final=0.2",
]


def _cfg(body: str, tmp_path, iterations: int):
    preset = "mover_formation" if body.startswith("mover") else "smoke"
    extra = {
        "mover": [],
        "mover_team_noise": SCHEDULED_TEAM_NOISE,
        "mover_select_best": ["shaping.select_best_window=2"],
        # the groups change size between iterations (teamhoi.rl.team_size_draw)
        "mover_per_reset": ["envs.team_size_draw=per_reset"],
        "humanoid_per_reset": TINY_AMP + ["envs.team_size_draw=per_reset"],
    }.get(body, TINY_AMP)
    if body.startswith("humanoid") and not C.MOTIONS_DIR.joinpath("far_table_stage1.yaml").exists():
        pytest.skip("assets/motions/far_table_stage1.yaml not present")
    return C.load_config(
        preset,
        overrides=TINY + extra + [f"iterations={iterations}", f"output_dir={tmp_path}", "envs.eval_team_sizes=[]"],
    )


def _all_tensors(trainer) -> dict[str, torch.Tensor]:
    out = {f"model.{k}": v for k, v in trainer.learner.model.state_dict().items()}
    opt = trainer.learner.optimizer.state_dict()["state"]
    for pid, st in opt.items():
        for k, v in st.items():
            if torch.is_tensor(v):
                out[f"adam.{pid}.{k}"] = v
    if trainer.disc is not None:
        sd = trainer.disc.state_dict()
        for name, val in _flatten(sd, "disc").items():
            out[name] = val
    if trainer.selector is not None and trainer.selector.best_state is not None:
        out.update(_flatten(trainer.selector.best_state, "selected"))
        out["selected.score"] = torch.tensor(trainer.selector.best_score, dtype=torch.float64)
        out["selected.iteration"] = torch.tensor(trainer.selector.best_iteration)
    return out


def _flatten(obj, prefix):
    out = {}
    if torch.is_tensor(obj):
        out[prefix] = obj
    elif isinstance(obj, np.ndarray) and obj.dtype != object:
        out[prefix] = torch.from_numpy(np.ascontiguousarray(obj))
    elif isinstance(obj, dict):
        for k, v in obj.items():
            out.update(_flatten(v, f"{prefix}.{k}"))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            out.update(_flatten(v, f"{prefix}.{i}"))
    return out


@pytest.mark.parametrize(
    "body", ["mover", "humanoid", "mover_team_noise", "mover_select_best", "mover_per_reset", "humanoid_per_reset"]
)
def test_resume_is_bit_exact(body, tmp_path):
    from teamhoi.train.single_process import SingleProcessTrainer

    N = 4
    straight = SingleProcessTrainer(_cfg(body, tmp_path / "a", N))
    last_a = [straight.iteration() for _ in range(N)][-1]

    half = SingleProcessTrainer(_cfg(body, tmp_path / "b", N))
    for _ in range(N // 2):
        half.iteration()
    path = half.save(tmp_path / "b")
    assert path == tmp_path / "b" / "policy" / ckpt.checkpoint_name(N // 2)
    assert (tmp_path / "b" / "discriminator" / path.name).is_file() == (half.disc is not None)
    del half

    resumed = _resume(_cfg(body, tmp_path / "b", N), tmp_path / "b")
    assert resumed.iteration_count == N // 2
    last_b = [resumed.iteration() for _ in range(N - N // 2)][-1]
    _assert_same_run(body, straight, resumed, last_a, last_b)


def _resume(cfg, run):
    """A trainer built from scratch after every global RNG was disturbed (the resumed run must
    not depend on where they happen to be), loaded as `teamhoi train --resume` loads it."""
    from teamhoi.train.single_process import SingleProcessTrainer

    torch.manual_seed(12345)
    np.random.seed(12345)
    random.seed(12345)
    resumed = SingleProcessTrainer(cfg)
    resumed.load_state_dict(ckpt.load_newest(run, "policy", with_discriminators=resumed.disc is not None)[1])
    return resumed


def _assert_same_run(body, straight, resumed, last_a, last_b):
    N = straight.iteration_count
    a, b = _all_tensors(straight), _all_tensors(resumed)
    assert a.keys() == b.keys() and len(a) > 10
    if body == "mover_select_best":
        assert any(k.startswith("selected.") for k in a), "no snapshot was selected in the run"
    differing = [k for k in a if not torch.equal(a[k], b[k])]
    assert not differing, f"tensors differ after resume: {differing[:10]}"
    assert straight.policy_version == resumed.policy_version == N
    assert straight.samples == resumed.samples
    for k in ("reward/task", "reward/combined", "samples"):
        assert last_a[k] == last_b[k], k
    if body.endswith("per_reset"):  # environments did move, and the resumed groups are the straight run's
        assert last_a["team_size_draw/moved"] == last_b["team_size_draw/moved"]
        assert [g.num_envs for g in straight.sampler.groups] == [g.num_envs for g in resumed.sampler.groups]
        assert last_a["team_size_draw/moved"] > 0


def test_a_run_in_the_earlier_single_process_layout_resumes_bit_exactly(tmp_path):
    """The trainers' layout before this one (checkpoint schema 2): one file per iteration at
    the run root holding policy and discriminators (kind "trainer"), listed in a version-1
    index. It resumes bit-exactly; the continued run writes policy/ and discriminator/ and
    leaves the old file as it was."""
    from teamhoi.train.single_process import SingleProcessTrainer

    N, run = 4, tmp_path / "b"
    straight = SingleProcessTrainer(_cfg("humanoid", tmp_path / "a", N))
    last_a = [straight.iteration() for _ in range(N)][-1]
    half = SingleProcessTrainer(_cfg("humanoid", run, N))
    for _ in range(N // 2):
        half.iteration()
    # the schema-2 trainer's writer: its state (policy and discriminators in one) at the run root
    state = {**half.state_dict(), "schema_version": 2, "kind": "trainer", "iteration": N // 2}
    old = run / ckpt.checkpoint_name(N // 2)
    run.mkdir(parents=True)
    ckpt.atomic_torch_save(state, old)
    entries = [{"kind": "trainer", "iteration": N // 2, "path": old.name}]
    index = {"format": "teamhoi-checkpoints", "version": 1, "mode": "single-process", "iterations": N}
    (run / "checkpoints.json").write_text(json.dumps({**index, "state": "interrupted", "checkpoints": entries}))
    written = old.read_bytes()
    del half, state

    resumed = _resume(_cfg("humanoid", run, N), run)
    assert resumed.iteration_count == N // 2
    last_b = [resumed.iteration() for _ in range(N - N // 2)][-1]
    _assert_same_run("humanoid", straight, resumed, last_a, last_b)
    resumed.save(run)
    assert old.read_bytes() == written
    doc = json.loads((run / "checkpoints.json").read_text())
    assert doc["version"] == 2 and [(c["kind"], c["iteration"], c["path"]) for c in doc["checkpoints"]] == [
        ("policy", N // 2, old.name),
        ("policy", N, f"policy/{ckpt.checkpoint_name(N)}"),
        ("discriminator", N // 2, old.name),
        ("discriminator", N, f"discriminator/{ckpt.checkpoint_name(N)}"),
    ]


def test_a_policy_checkpoint_without_its_discriminators_is_skipped(tmp_path):
    """A trainer writes an iteration's discriminator checkpoint before its policy checkpoint;
    an iteration whose discriminator file is gone (or does not load) is passed over, said in
    one line, for the newest complete pair."""
    for it in (1, 2):
        ckpt.save_checkpoint(tmp_path, it, {"discriminators": {"w": torch.tensor([it])}}, kind="discriminator")
    for it in (1, 2, 3):  # plain tensors for the policy parts (no `learner`: no deployable policy)
        ckpt.save_checkpoint(tmp_path, it, {"x": torch.tensor([it])})
    (tmp_path / "discriminator" / ckpt.checkpoint_name(2)).write_bytes(b"")
    said: list[str] = []
    entry, state = ckpt.load_newest(tmp_path, with_discriminators=True, announce=said.append)
    assert entry.iteration == 1 and int(state["x"]) == 1 and int(state["discriminators"]["w"]) == 1
    assert said == [
        f"checkpoint {tmp_path / 'policy' / ckpt.checkpoint_name(3)} (no discriminator checkpoint of iteration 3 "
        f"beside it) does not load; taking the newest that does: "
        f"{tmp_path / 'policy' / ckpt.checkpoint_name(1)} (iteration 1)"
    ]


def test_restoring_only_the_learner_is_not_enough(tmp_path):
    """Control: the comparison above can fail. Restoring the networks and optimiser but not
    the sampler (environments mid-episode, action noise) gives different parameters."""
    from teamhoi.train.single_process import SingleProcessTrainer

    straight = SingleProcessTrainer(_cfg("mover", tmp_path / "a", 4))
    for _ in range(4):
        straight.iteration()
    half = SingleProcessTrainer(_cfg("mover", tmp_path / "b", 4))
    half.iteration(), half.iteration()
    state = half.state_dict()
    partial = SingleProcessTrainer(_cfg("mover", tmp_path / "c", 4))
    partial.learner.load_state_dict(state["learner"])
    partial.sync_sampler()
    partial.iteration(), partial.iteration()
    ta, tb = _all_tensors(straight), _all_tensors(partial)
    assert any(not torch.equal(ta[k], tb[k]) for k in ta)


def test_checkpoint_files_are_atomic_and_pruned(tmp_path):
    for it in range(1, 6):
        ckpt.save_checkpoint(tmp_path, it, {"x": torch.tensor([it])}, keep=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoints.json", "policy"]
    names = sorted(p.name for p in (tmp_path / "policy").iterdir())
    assert names == [ckpt.checkpoint_name(4), ckpt.checkpoint_name(5)]
    # the index lists exactly the checkpoints kept (teamhoi.train.checkpoint_index)
    assert [(e.kind, e.iteration, e.path.name) for e in ckpt.run_index(tmp_path).entries] == [
        ("policy", 4, ckpt.checkpoint_name(4)),
        ("policy", 5, ckpt.checkpoint_name(5)),
    ]
    (tmp_path / "policy" / "ckpt_00000009.pt.abc.tmp").write_bytes(b"partial")  # debris of a crash
    state = ckpt.load_newest(tmp_path)[1]
    assert state["iteration"] == 5 and int(state["x"]) == 5 and "rng" in state
