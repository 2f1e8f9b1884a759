"""`teamhoi bench pipeline`'s wire figures: bytes per agent-step of each stream, from real
sampled chunks encoded as the actor encodes them."""

from __future__ import annotations

import re

from teamhoi.bench.pipeline import chunk_wire_bytes, print_wire_table
from teamhoi.config import load_config


def test_lean_wire_is_smaller_in_each_stream():
    cfg = load_config("smoke", overrides=["torch_threads=1"])
    b = chunk_wire_bytes(cfg, 2, num_envs=1, horizon=8)
    assert 0 < b["learner"] < b["learner_raw"] < b["learner_before"]
    assert 0 < b["discriminator"] < b["discriminator_raw"] < b["discriminator_before"] == 4 * (625 + 5)
    # at T = 8 the 4 history frames weigh 4/8 of a frame: < (8 + 4 + resets) / 40 of the windows
    assert b["discriminator_raw"] < 0.45 * b["discriminator_before"]


def test_wire_table_ends_with_the_figure_line(capsys):
    cfg = load_config("smoke", overrides=["torch_threads=1"])
    print_wire_table(cfg, [1, 2], num_envs=1, horizon=6)
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert re.fullmatch(r"wire: n=2 learner \d+ B, discriminator \d+ B per agent-step", last), last
