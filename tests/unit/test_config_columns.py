"""The RolloutChunk column table (teamhoi.rl.columns) used by the proto codec."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from teamhoi.rl import columns as col
from teamhoi.rl.batch import RolloutChunk


def _chunk(T=3, E=2, n=3, P=10, A=4, amp=True) -> RolloutChunk:
    f = np.float32
    return RolloutChunk(
        team_size=n, table="square", policy_version=1, discriminator_version=2,
        obs_proprio=np.zeros((T, E, n, P), f), obs_object=np.zeros((T, E, n, 201), f),
        obs_goal=np.zeros((T, E, n, 3), f), obs_teammates=np.zeros((T, E, n, n - 1, 9), f),
        actions=np.zeros((T, E, n, A), f), log_probs=np.zeros((T, E, n), f), values=np.zeros((T, E, n), f),
        task_rewards=np.zeros((T, E, n), f), style_rewards=np.zeros((T, E, n), f), rewards=np.zeros((T, E, n), f),
        dones=np.zeros((T, E), bool), bootstrap_values=np.zeros((E, n), f),
        amp_windows=np.zeros((T, E, n, 625), f) if amp else None,
        np_dist_windows=np.zeros((T, E, n, 5), f) if amp else None,
    )


def test_columns_name_every_array_field():
    names = [f.name for f in dataclasses.fields(RolloutChunk) if f.name not in col.META_FIELDS]
    assert list(col.COLUMN_NAMES) == names
    assert col.BY_NAME["dones"].dtype == np.bool_ and col.BY_NAME["obs_teammates"].rank == 5


def test_check_chunk_accepts_valid_chunks():
    col.check_chunk(_chunk())
    col.check_chunk(_chunk(n=1))  # no teammates: (T, E, 1, 0, 9)
    col.check_chunk(_chunk(amp=False))  # mover: AMP columns absent


@pytest.mark.parametrize("name, bad, fragment", [
    ("log_probs", np.zeros((3, 2, 3), np.float64), "dtype float64"),
    ("values", np.zeros((3, 2), np.float32), "rank 2"),
    ("obs_teammates", np.zeros((3, 2, 3, 3, 9), np.float32), "dimension m is 3, expected 2"),
    ("bootstrap_values", np.zeros((5, 3), np.float32), "dimension E is 5, expected 2"),
    ("actions", None, "missing"),
])
def test_check_chunk_names_the_bad_column(name, bad, fragment):
    c = _chunk()
    setattr(c, name, bad)
    with pytest.raises(ValueError) as e:
        col.check_chunk(c)
    assert f"column {name}" in str(e.value) and fragment in str(e.value)
