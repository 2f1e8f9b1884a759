"""Sharded ingress's pure parts (services.update.shard_ingress): the ownership of env groups
(contiguous runs of the sorted (actor, group order) list, balanced by agent steps; rank 0
owns all with fewer groups than replicas; its version grows only when it changes) and the
update's plan of shards from where the chunks are held."""

from __future__ import annotations

import pytest

from services.update.shard_ingress import OwnerMap, shard_plan, shard_sizes


def test_ownership_is_contiguous_balanced_and_versioned():
    owners = OwnerMap(["", "10.0.0.2:4000"])
    assert owners.register("b", [("n1", 1, 3)]) == ([""], 1)  # one group for two replicas: rank 0's
    assert owners.register("b", [("n1", 1, 3), ("n2", 2, 6)]) == (["", "10.0.0.2:4000"], 2)
    # a registration sorting before moves the cut; a repeated one changes nothing
    assert owners.register("a", [("n1", 1, 3), ("n2", 2, 6)]) == (["", ""], 3)
    assert owners.register("a", [("n1", 1, 3), ("n2", 2, 6)]) == (["", ""], 3)
    assert owners.register("b", [("n1", 1, 3), ("n2", 2, 6)]) == (["10.0.0.2:4000"] * 2, 3)
    assert owners.follower_tables() == {1: {"version": 3, "owners": {"b": {"n1": 1, "n2": 2}}}}
    one = OwnerMap([""])  # a group of one owns everything
    assert one.register("a", [("n1", 1, 3), ("n2", 2, 6)]) == (["", ""], 1)
    with pytest.raises(ValueError, match="rank 0's own"):
        OwnerMap(["x"])


def test_shard_plan_follows_the_holders_and_falls_back_to_holder_order():
    # everything on rank 0 (actors of before): the balanced cut of shard_sizes, as always
    weights = [12, 36, 24, 48]
    ranks, ordered = shard_plan([0, 0, 0, 0], weights, 2)
    cut = shard_sizes(weights, 2)
    assert ordered and ranks == [0] * cut[0] + [1] * cut[1]
    # the follower holds its run; rank 0's chunks around it stay with rank 0
    assert shard_plan([0, 0, 1, 1], [1, 1, 1, 1], 2) == ([0, 0, 1, 1], True)
    # an actor of before sent a follower-owned chunk to rank 0: it is handed to the follower
    assert shard_plan([0, 0, 0, 1], [1, 1, 1, 1], 2) == ([0, 0, 1, 1], True)
    # followers' chunks out of rank order (two maps in one round): each keeps what it holds
    ranks, ordered = shard_plan([0, 2, 1, 2], [1, 1, 1, 1], 3)
    assert not ordered and ranks == [0, 2, 1, 2]
    # a follower that holds nothing gets one of rank 0's chunks
    ranks, ordered = shard_plan([0, 2, 0, 2], [1, 1, 1, 1], 3)
    assert set(ranks) == {0, 1, 2}
    with pytest.raises(ValueError, match="every replica needs one"):
        shard_plan([1, 1], [1, 1], 2)
