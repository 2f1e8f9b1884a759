"""The learner group's pickle-free wire (services.wire.group_wire, issue 32): signed values
refuse every change, other keys and other sessions; messages round-trip state and chunks
exactly; every declared dtype, shape, byte count and extent is checked before a tensor is
viewed; a frame declaring more than the config's limit is refused before allocation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from chunk_factory import _make_chunks, _net_cfg

from services.update.learner_group import _frame
from services.wire.group_wire import ALIGN, ForgedValue, Signer, group_key, pack, unpack


def test_signed_values_refuse_changes_other_keys_other_sessions_and_other_secrets():
    signer = Signer(group_key("run-token"), "session-a")
    value = signer.sign("group/rank/1", {"rank": 1, "nonce": "n"})
    assert signer.open("group/rank/1", value) == {"rank": 1, "nonce": "n"}
    forged = [
        value.replace(b'"rank":1', b'"rank":2'),
        value[:-1],
        b"",
        b"x" * 200,
        value[1:],
        json.dumps({"rank": 1, "nonce": "n"}).encode(),
    ]
    for raw in forged:
        with pytest.raises(ForgedValue, match="not signed with this group's secret"):
            signer.open("group/rank/1", raw)
    with pytest.raises(ForgedValue):
        signer.open("group/rank/2", value)  # copied to another key
    with pytest.raises(ForgedValue):
        Signer(group_key("run-token"), "session-b").open("group/rank/1", value)  # an earlier group's
    with pytest.raises(ForgedValue):
        Signer(group_key("another-token"), "session-a").open("group/rank/1", value)
    assert group_key("run-token") != group_key("another-token") and len(group_key("run-token")) == 32
    with pytest.raises(ValueError, match="no group secret"):
        group_key("")


def test_messages_round_trip_state_and_chunks_exactly():
    from teamhoi.nn.actor_critic import ActorCritic

    model = ActorCritic(_net_cfg())
    chunks = _make_chunks(model, team_sizes=(1, 3), T=4, E=2, seed=3)
    state = {
        "model": model.state_dict(),
        "opt": {"state": {0: {"step": torch.tensor(3.0)}}, "groups": [(0.9, 0.999)]},
        "rng": {"state": 2**100 + 7, "inc": 5},
        "version": 4,
        "none": None,
        "nan": math.nan,
        "flag": True,
        "bf16": torch.ones(3, dtype=torch.bfloat16),
        "empty": torch.empty(0, 5),
        "scalar": torch.tensor(2.5),
    }
    buffer, header = pack(
        {"state": state, "shard": chunks, "windows": (np.ones((3, 625), np.float32), np.array([True, False, True]))}
    )
    back = unpack(buffer, header)
    for k, v in state["model"].items():
        assert torch.equal(back["state"]["model"][k], v) and back["state"]["model"][k].dtype == v.dtype, k
    assert back["state"]["opt"]["state"][0]["step"].item() == 3.0 and back["state"]["opt"]["groups"] == [(0.9, 0.999)]
    assert back["state"]["rng"] == {"state": 2**100 + 7, "inc": 5} and back["state"]["version"] == 4
    assert back["state"]["none"] is None and math.isnan(back["state"]["nan"]) and back["state"]["flag"] is True
    assert back["state"]["bf16"].dtype == torch.bfloat16 and back["state"]["empty"].shape == (0, 5)
    assert back["state"]["scalar"].shape == () and back["state"]["scalar"].item() == 2.5
    for got, sent in zip(back["shard"], chunks):
        assert (got.team_size, got.table, got.policy_version) == (sent.team_size, sent.table, sent.policy_version)
        for name, array in sent.array_fields().items():
            assert np.array_equal(getattr(got, name), array) and getattr(got, name).dtype == array.dtype, name
        assert got.amp_windows is None
    assert back["windows"][0].shape == (3, 625) and back["windows"][1].tolist() == [True, False, True]


def test_pack_sends_only_data():
    for bad in (lambda: 0, {1, 2}, {(1, 2): 3}, np.array(["a"]), torch.zeros(2, dtype=torch.complex64)):
        with pytest.raises(TypeError, match="group message"):
            pack({"x": bad})


def _forge(header: dict, payload: int) -> tuple[torch.Tensor, int]:
    raw = json.dumps(header).encode()
    start = (len(raw) + ALIGN - 1) // ALIGN * ALIGN
    buffer = torch.zeros(start + payload, dtype=torch.uint8)
    buffer[: len(raw)] = torch.frombuffer(bytearray(raw), dtype=torch.uint8)
    return buffer, len(raw)


@pytest.mark.parametrize(
    "entry, why",
    [
        (["object", [2], 0, 16], "is not \\[dtype"),
        (["float32", [2] * 9, 0, 16], "rank 9 > 8"),
        (["float32", [10**12], 0, 16], "shape: 1000000000000 is not an integer"),
        (["float32", [4], 0, 8], "8 bytes for shape \\[4\\] of float32 \\(16\\)"),
        (["float32", [4], 64, 16], "offset: 64 is not an integer in \\[0, 48\\]"),
        (["float32", [2], 4, 8], "not 64-byte aligned"),
        (["float32", [-1], 0, 16], "shape: -1"),
    ],
)
def test_every_declared_figure_is_checked_before_a_view(entry, why):
    buffer, header = _forge({"tree": {"T": 0}, "tensors": [entry]}, 64)
    with pytest.raises(ForgedValue, match=why):
        unpack(buffer, header)


def test_unknown_nodes_and_references_are_refused():
    for tree, why in (
        ({"T": 1}, "tensor reference: 1"),
        ({"X": 0}, "unknown node 'X'"),
        ({"C": {"evil": 1}}, "unknown node 'C'"),
        ({"a": 1, "b": 2}, "not a tree node"),
    ):
        buffer, header = _forge({"tree": tree, "tensors": [["uint8", [1], 0, 1]]}, 64)
        with pytest.raises(ForgedValue, match=why):
            unpack(buffer, header)


def test_a_frame_beyond_the_configs_limit_is_refused_before_allocation():
    frame = {"type": "update", "header": 100, "bytes": 10**15, "mac": "0" * 64}
    with pytest.raises(ForgedValue, match="declares 1000000000000000 bytes .* <= 5000 \\(group_message_limit"):
        _frame(frame, 5000)
    assert _frame({**frame, "bytes": 5000}, 5000) == ("update", 100, 5000, "0" * 64)
    for bad in ({**frame, "type": "exec"}, {**frame, "bytes": "5"}, {**frame, "header": 0}, {"type": "stop"}):
        with pytest.raises(ForgedValue):
            _frame(bad, 5000)
