"""The CooHOI* baseline preset (spec 11) trains end to end with its own task variant.

`coohoi_star_N` pairs the self-attention-only network with the CooHOI* task (fixed contact
point per agent, approach-angle reward in place of formation and walking position); a
shrunken copy must run one single-process iteration with the real humanoid and log the
approach term and no formation term.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

SMALL = """
iterations: 1
envs: {tables: [square], envs_per_group: 2, episode_length: 32}
ppo: {horizon: 8, epochs: 1, minibatch_size: 16}
amp: {hidden_sizes: [64, 32], minibatch_size: 32, epochs: 1, replay_size: 1024, replay_keep_prob: 0.5,
      demo_buffer_size: 1024, demo_refresh: 64}
network: {tokenizer_hidden: [32], ffn_dim: 32, num_layers: 2, head_hidden: [32, 32]}
"""


def test_coohoi_star_preset_uses_the_coohoi_task(tmp_path):
    (tmp_path / "small.yaml").write_text(SMALL)
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "teamhoi.cli",
            "train",
            "--single-process",
            "--preset",
            "coohoi_star_2",
            "--config",
            str(tmp_path / "small.yaml"),
            "--output",
            str(tmp_path / "run"),
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stdout.strip().splitlines()[-1].startswith("done: iterations=1 ")
    record = json.loads((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()[-1])
    assert 0.0 <= record["reward/r_approach"] <= 1.0
    assert "reward/r_form" not in record and "reward/r_cov" not in record


def test_mismatched_variant_and_network_is_refused():
    from teamhoi.config import ConfigError, load_config

    try:
        load_config("stage1", overrides=["envs.task_variant=coohoi_star"])
    except ConfigError as e:
        assert "envs.task_variant" in str(e) and "network.architecture" in str(e)
    else:
        raise AssertionError("a CooHOI* task with the TeamHOI network was accepted")
