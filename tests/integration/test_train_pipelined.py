"""The pipelined trainer (sampler in a spawned child process, `teamhoi.train.pipelined`):

- with max_policy_lag 0 it is the single-process trainer bit for bit (same weights, same
  rewards), so the overlap is the only thing the pipelined mode changes;
- with max_policy_lag 1 every batch after the first was collected by the previous policy
  version, and a checkpointed, resumed run continues bit-exactly (the batch collected ahead
  travels in the checkpoint);
- bad values are refused naming the field.

Real CarryEnv / MuJoCo and real PPO (and real discriminators for the humanoid) on tiny configs.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tiny_settings import TINY_AMP, TINY_TRAINER

from teamhoi import config as C

TINY = ["envs.team_sizes=[2,3]", *TINY_TRAINER, "envs.agents_per_group=6", "envs.eval_team_sizes=[]"]


def _cfg(tmp_path, lag: int, body: str = "mover", draw: str = "fixed"):
    preset = "mover_formation" if body == "mover" else "smoke"
    extra = [] if body == "mover" else TINY_AMP
    if body == "humanoid" and not C.MOTIONS_DIR.joinpath("far_table_stage1.yaml").exists():
        pytest.skip("assets/motions/far_table_stage1.yaml not present")
    return C.load_config(
        preset,
        overrides=TINY + extra + [f"output_dir={tmp_path}", f"max_policy_lag={lag}", f"envs.team_size_draw={draw}"],
    )


def _params(trainer) -> list[torch.Tensor]:
    return [t.detach().clone() for t in trainer.learner.model.state_dict().values()]


def _same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b))


# per_reset: the sampler's groups change size between iterations (teamhoi.rl.team_size_draw)
@pytest.mark.parametrize("draw", ["fixed", "per_reset"])
def test_lag0_equals_single_process(tmp_path, draw):
    from teamhoi.train.pipelined import PipelinedTrainer
    from teamhoi.train.single_process import SingleProcessTrainer

    single = SingleProcessTrainer(_cfg(tmp_path / "a", 0, draw=draw))
    m_single = [single.iteration() for _ in range(3)]
    if draw == "per_reset":
        assert sum(m["team_size_draw/moved"] for m in m_single) > 0
    with PipelinedTrainer(_cfg(tmp_path / "b", 0, draw=draw)) as piped:
        m_piped = [piped.iteration() for _ in range(3)]
        assert _same(_params(single), _params(piped))
        assert piped.samples == single.samples and piped.policy_version == single.policy_version == 3
    for a, b in zip(m_single, m_piped):
        assert a["reward/task"] == b["reward/task"] and a["loss/ppo_total_loss"] == b["loss/ppo_total_loss"]
        assert b["policy_lag"] == 0.0


def test_lag1_overlaps_and_differs(tmp_path):
    from teamhoi.train.pipelined import PipelinedTrainer
    from teamhoi.train.single_process import SingleProcessTrainer

    single = SingleProcessTrainer(_cfg(tmp_path / "a", 0))
    for _ in range(3):
        single.iteration()
    with PipelinedTrainer(_cfg(tmp_path / "b", 1)) as piped:
        ms = [piped.iteration() for _ in range(3)]
        # first batch: collected with v0 and used at v0; then each is one version behind.
        assert [m["policy_lag"] for m in ms] == [0.0, 1.0, 1.0]
        assert all(np.isfinite(m["loss/ppo_total_loss"]) for m in ms)
        # batch 2 was collected with v0 instead of v1: the runs must part ways.
        assert not _same(_params(single), _params(piped))


@pytest.mark.parametrize("body", ["mover", "humanoid"])
def test_lag1_resume_is_bit_exact(body, tmp_path):
    from teamhoi.train import checkpoint as ckpt
    from teamhoi.train.pipelined import PipelinedTrainer

    N = 4
    with PipelinedTrainer(_cfg(tmp_path / "a", 1, body)) as straight:
        last_a = [straight.iteration() for _ in range(N)][-1]
        params_a = _params(straight)
    with PipelinedTrainer(_cfg(tmp_path / "b", 1, body)) as half:
        for _ in range(N // 2):
            half.iteration()
        half.save(tmp_path / "b")
    torch.manual_seed(12345)  # disturb the global RNGs: only the checkpoint may make it agree
    np.random.seed(54321)
    with PipelinedTrainer(_cfg(tmp_path / "b", 1, body)) as resumed:
        resumed.load_state_dict(
            ckpt.load_newest(tmp_path / "b", "policy", with_discriminators=resumed.disc is not None)[1]
        )
        assert resumed.iteration_count == N // 2
        last_b = [resumed.iteration() for _ in range(N - N // 2)][-1]
        assert _same(params_a, _params(resumed))
    assert last_a["reward/task"] == last_b["reward/task"]
    assert last_a["loss/ppo_total_loss"] == last_b["loss/ppo_total_loss"]


def test_bad_lag_is_refused(tmp_path):
    from teamhoi.train.pipelined import PipelinedTrainer

    with pytest.raises(ValueError, match="max_policy_lag=2.*allowed values \\[0, 1\\]"):
        PipelinedTrainer(_cfg(tmp_path, 2))
