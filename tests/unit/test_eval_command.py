"""`teamhoi eval` end to end: random policy, humanoids, JSON and a tiny team video.

Runs in a subprocess so MUJOCO_GL takes effect before MuJoCo is imported (as in
test_motion_mujoco); skipped with the reason when no offscreen GL backend works."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def test_eval_random_policy_writes_json_and_video(tmp_path):
    out_json, out_mp4 = tmp_path / "eval.json", tmp_path / "team.mp4"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_NUM_THREADS="1")
    cmd = [
        sys.executable,
        "-m",
        "teamhoi.cli",
        "eval",
        "--random-policy",
        "--team-sizes",
        "2,3",
        "--tables",
        "square",
        "--episodes",
        "3",
        "--episode-length",
        "30",
        "--num-envs",
        "2",
        "--json",
        str(out_json),
        "--video",
        str(out_mp4),
        "--video-size",
        "96x64",
    ]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    if r.returncode != 0 and "offscreen rendering failed" in r.stderr:
        pytest.skip(f"no offscreen GL backend ({env['MUJOCO_GL']}): {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stderr
    assert "RANDOM POLICY" in r.stdout and "SR 95% CI" in r.stdout
    doc = json.loads(out_json.read_text())
    assert doc["policy"]["kind"] == "random"
    assert [(x["table"], x["team_size"]) for x in doc["results"]] == [("square", 2), ("square", 3)]
    for x in doc["results"]:
        assert x["episodes"] == 3 and 0.0 <= x["success_rate"] <= 1.0
        lo, hi = x["success_ci95"]
        assert 0.0 <= lo <= x["success_rate"] <= hi <= 1.0
        assert x["distance_mean"] >= 0.03
        assert x["coop_ratio_mean"] is None or 0.0 <= x["coop_ratio_mean"] <= 1.0
        assert x["mean_abs_jerk"] is None or x["mean_abs_jerk"] >= 0.0
    assert len(doc["episodes"]) == 6 and all(1 <= e["length"] <= 30 for e in doc["episodes"])

    import imageio.v2 as imageio

    frames = [f for f in imageio.get_reader(str(out_mp4))]  # (list() trips over nframes = inf)
    assert doc["video"]["frames"] == len(frames) >= 2
    assert frames[0].shape == (64, 96, 3) and frames[0].std() > 1.0  # not a blank image


def test_eval_rejects_bad_arguments():
    r = subprocess.run(
        [sys.executable, "-m", "teamhoi.cli", "eval", "--random-policy", "--tables", "sofa"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "unknown table(s) ['sofa']" in r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "teamhoi.cli", "eval", "--checkpoint", "/nonexistent/run"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "no such file or folder" in r.stderr


def test_eval_resumes_from_the_finished_shards(tmp_path):
    """--out keeps each finished shard; --resume takes them and runs only the missing ones: the
    same tables. A shard of other settings is refused, not mixed in."""
    out = tmp_path / "run"
    base = [
        sys.executable,
        "-m",
        "teamhoi.cli",
        "eval",
        "--random-policy",
        "--tables",
        "paper",
        "--paper-tables",
        "1",
        "--cells",
        "square:2,rectangle:2,round:2",
        "--episodes",
        "4",
        "--shard-episodes",
        "2",
        "--num-envs",
        "2",
        "--episode-length",
        "30",
        "--out",
        str(out),
        "--no-progress",
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")

    def run(*extra):
        return subprocess.run(base + list(extra), cwd=REPO, env=env, capture_output=True, text=True, timeout=300)

    r = run()
    assert r.returncode == 0, r.stderr
    first = json.loads((out / "tables.json").read_text())["tables"]
    shards = sorted((out / "shards").glob("*.json"))
    assert len(shards) == 3 * 2
    shards[3].unlink()
    r = run("--resume")
    assert r.returncode == 0, r.stderr
    assert "resume: 5 of 6 shard(s) taken" in r.stdout
    assert json.loads((out / "tables.json").read_text())["tables"] == first
    r = run("--resume", "--seed", "1")
    assert r.returncode == 2 and "a shard of another evaluation" in r.stderr
