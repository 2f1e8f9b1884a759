"""The shipped mover policy (issue 35, item 4): `teamhoi eval` and `teamhoi play` run the
policy under assets/policies/mover_carry/ when no --checkpoint is given, and that policy still
carries (a few episodes at n = 4 succeed).

The plumbing is tested with an UNTRAINED export of the mover_finetune network (built as the
trainer builds it, exported as every checkpoint exports it, shipped in fp16 the way an
oversized policy would be): it must load and run in the real CarryEnv; its figures mean
nothing. The carrying test needs the trained asset and is skipped, with the reason, while
none is shipped (`teamhoi bench mover-carry-report RUN --ship` writes it)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
import torch

from teamhoi.train import policy_export as PE


def _untrained_run(tmp_path: Path) -> Path:
    from teamhoi.config import load_config
    from teamhoi.constants import body_kind
    from teamhoi.rl.rollout import build_actor_critic

    torch.manual_seed(0)
    cfg = load_config("mover_finetune")
    kind = body_kind("mover")
    model = build_actor_critic(cfg, kind.proprio_dim, kind.action_dim)
    payload = {
        "config": cfg.to_dict(),
        "iteration": 0,
        "learner": {"network_config": model.cfg.to_dict(), "policy_version": 0},
    }
    run = tmp_path / "run"
    PE.export_policy(payload, model.state_dict(), "last", run)
    return run


def _eval(argv: list[str]) -> int:
    from teamhoi.commands import eval as eval_cmd

    p = argparse.ArgumentParser(prog="teamhoi eval")
    eval_cmd.add_arguments(p)
    return eval_cmd.run(p.parse_args(argv))


def test_an_export_ships_in_fp16_and_eval_finds_it_by_default(tmp_path, monkeypatch):
    run = _untrained_run(tmp_path)
    size32 = (run / PE.POLICY_FILE).stat().st_size
    PE.ship_policy(run, tmp_path / "as_is")  # under the 4 MB limit: float32, as trained
    assert json.loads((tmp_path / "as_is" / PE.POLICY_META).read_text())["stored_dtype"] == "float32"
    # a limit well below the float32 file: shipped as fp16 (about half the bytes), and said so
    shipped = PE.ship_policy(run, tmp_path / "assets", max_bytes=int(0.75 * size32))
    meta = json.loads((tmp_path / "assets" / PE.POLICY_META).read_text())
    assert meta["stored_dtype"] == "float16" and shipped.stat().st_size < 0.6 * size32
    tensors, _ = PE.load_policy(shipped)
    assert all(v.dtype == torch.float32 for v in tensors.values() if v.is_floating_point())
    with pytest.raises(ValueError, match=r"even in fp16, over the 1000 allowed"):
        PE.ship_policy(run, tmp_path / "small", max_bytes=1000)
    with pytest.raises(FileNotFoundError, match=r"no policy.safetensors"):
        PE.ship_policy(tmp_path / "nothing", tmp_path / "x")

    # no --checkpoint: the shipped policy, run in the real mover CarryEnv at n = 4
    monkeypatch.setattr(PE, "SHIPPED_POLICY", shipped)
    out = tmp_path / "eval.json"
    argv = ["--team-sizes", "4", "--tables", "square", "--episodes", "1", "--episode-length", "8"]
    assert _eval(argv + ["--num-envs", "1", "--no-progress", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["policy"]["path"] == str(shipped) and doc["policy"]["body"] == "mover"
    # the body it was trained with (the mover stages' hand gain and grip point), not the defaults
    trained = {"mover_hand_gain": 2.0, "mover_hand_forward": 0.25, "mover_grip_height": 0.03}
    assert meta["body_options"] == trained and doc["policy"]["body_options"] == trained
    assert doc["settings"]["body_options"] == trained
    assert doc["results"][0]["team_size"] == 4 and doc["results"][0]["episodes"] == 1


def test_without_a_shipped_policy_eval_and_play_say_what_to_do(tmp_path, monkeypatch, capsys):
    from teamhoi.commands import play
    from teamhoi.errors import UserError

    monkeypatch.setattr(PE, "SHIPPED_POLICY", tmp_path / "none" / PE.POLICY_FILE)
    assert _eval(["--team-sizes", "4", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no --checkpoint given and no shipped policy at" in err[0] and "--ship" in err[0]
    p = argparse.ArgumentParser(prog="teamhoi play")
    play.add_arguments(p)
    with pytest.raises(UserError, match=r"no --checkpoint given and no shipped policy"):
        play.run(p.parse_args(["--team-size", "4"]))


@pytest.mark.skipif(
    not PE.SHIPPED_POLICY.is_file(),
    reason=f"no trained mover policy shipped at {PE.SHIPPED_POLICY} yet (issue 35: "
    "`teamhoi bench mover-carry-report RUN --ship` after a bench that carries)",
)
def test_the_shipped_policy_still_carries_at_n4(tmp_path):
    out = tmp_path / "eval.json"
    argv = ["--team-sizes", "4", "--tables", "square,rectangle,round", "--episodes", "2", "--deterministic"]
    assert _eval(argv + ["--num-envs", "2", "--no-progress", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["results"]
    successes = sum(round(r["success_rate"] * r["episodes"]) for r in rows)
    assert successes >= 5, f"the shipped team carried {successes} of 6 episodes at n = 4: {rows}"
