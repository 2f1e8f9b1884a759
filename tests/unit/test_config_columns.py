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
        team_size=n,
        table="square",
        policy_version=1,
        discriminator_version=2,
        obs_proprio=np.zeros((T, E, n, P), f),
        obs_object=np.zeros((T, E, n, 201), f),
        obs_goal=np.zeros((T, E, n, 3), f),
        obs_teammates=np.zeros((T, E, n, n - 1, 9), f),
        actions=np.zeros((T, E, n, A), f),
        log_probs=np.zeros((T, E, n), f),
        values=np.zeros((T, E, n), f),
        task_rewards=np.zeros((T, E, n), f),
        style_rewards=np.zeros((T, E, n), f),
        rewards=np.zeros((T, E, n), f),
        dones=np.zeros((T, E), bool),
        bootstrap_values=np.zeros((E, n), f),
        amp_windows=np.zeros((T, E, n, 625), f) if amp else None,
        np_dist_windows=np.zeros((T, E, n, 5), f) if amp else None,
    )


def test_columns_name_every_array_field():
    names = [f.name for f in dataclasses.fields(RolloutChunk) if f.name not in col.META_FIELDS]
    assert list(col.COLUMN_NAMES) == names
    assert col.BY_NAME["dones"].dtype == np.bool_ and col.BY_NAME["obs_teammates"].rank == 5
    # Every float column names a value range the receivers check (docs/reliability.md); the
    # bool and index columns have none (the perimeter index is range-checked by the codec);
    # only the AMP columns and the object state of the lean wire (teamhoi.rl.wire) may be absent.
    from teamhoi.rl.wire import OBJECT_STATE_COLUMNS

    for c in col.COLUMNS:
        if c.dtype in (np.bool_, np.uint8):
            assert c.bound is None, c.name
        else:
            assert c.dtype in (np.float32, np.float64) and c.bound in col.BOUND_HELP, c.name
    float64 = {c.name for c in col.COLUMNS if c.dtype == np.float64}
    assert float64 <= set(OBJECT_STATE_COLUMNS), float64  # poses kept exact for the rebuild
    assert {c.name for c in col.COLUMNS if c.optional} == {"amp_windows", "np_dist_windows", *OBJECT_STATE_COLUMNS}


@pytest.fixture(scope="module")
def sampled_chunks():
    """The chunks a real mover Sampler collects (team sizes 1 and 3, two steps)."""
    from teamhoi.config import load_config
    from teamhoi.rl.rollout import Sampler

    cfg = load_config(
        "mover_formation",
        overrides=[
            "envs.team_sizes=[1,3]",
            "envs.team_size_share=null",
            "envs.tables=[square]",
            "envs.envs_per_group=2",
            "ppo.horizon=2",
        ],
    )
    return Sampler(cfg).collect().chunks


def test_the_table_describes_the_chunks_a_sampler_makes(sampled_chunks):
    """Each column's dtype and symbolic shape match a real sampler's arrays (the codec and
    the services rely on it), and check_chunk accepts them."""
    assert [c.team_size for c in sampled_chunks] == [1, 3]
    for chunk in sampled_chunks:
        assert col.check_chunk(chunk) is None
        T, E, n = chunk.dones.shape + (chunk.team_size,)
        sizes = {
            **col.FIXED_SIZES,
            "T": T,
            "E": E,
            "n": n,
            "m": n - 1,
            "P": chunk.obs_proprio.shape[-1],
            "A": chunk.actions.shape[-1],
        }
        assert T == 2 and E >= 1
        for c in col.COLUMNS:
            arr = getattr(chunk, c.name)
            if arr is None:
                assert c.optional, c.name  # the mover carries no AMP windows
                continue
            assert arr.dtype == c.dtype, c.name
            assert arr.shape == tuple(sizes[s] for s in c.shape), c.name


def test_check_chunk_accepts_the_edge_shapes_and_refuses_a_mutated_one():
    for chunk in (_chunk(), _chunk(n=1), _chunk(amp=False)):  # n=1: (T, E, 1, 0, 9); mover: no AMP
        assert col.check_chunk(chunk) is None
    c = _chunk()
    c.dones = np.zeros((3, 5), bool)  # one column disagrees on E
    with pytest.raises(ValueError, match="column dones"):
        col.check_chunk(c)


@pytest.mark.parametrize(
    "name, bad, fragment",
    [
        ("log_probs", np.zeros((3, 2, 3), np.float64), "dtype float64"),
        ("values", np.zeros((3, 2), np.float32), "rank 2"),
        ("obs_teammates", np.zeros((3, 2, 3, 3, 9), np.float32), "dimension m is 3, expected 2"),
        ("bootstrap_values", np.zeros((5, 3), np.float32), "dimension E is 5, expected 2"),
        ("actions", None, "missing"),
    ],
)
def test_check_chunk_names_the_bad_column(name, bad, fragment):
    c = _chunk()
    setattr(c, name, bad)
    with pytest.raises(ValueError) as e:
        col.check_chunk(c)
    assert f"column {name}" in str(e.value) and fragment in str(e.value)
