"""The install step's proto build works from scratch (a fresh clone has no proto_gen/) and
its output imports as `services.wire.proto_gen...`, never as our library `teamhoi`."""

from __future__ import annotations

from services.wire import build_proto


def test_build_from_scratch(tmp_path):
    out = tmp_path / "gen"
    files = build_proto.build(out)
    names = {p.name for p in files}
    for stem in ("tensor", "trajectory", "service"):
        assert f"{stem}_pb2.py" in names and f"{stem}_pb2_grpc.py" in names
    for p in files:
        text = p.read_text()
        assert "from teamhoi.v1 import" not in text, p.name  # would resolve to the library package
    assert (
        "from services.wire.proto_gen.teamhoi.v1 import trajectory_pb2"
        in (out / "teamhoi" / "v1" / "service_pb2_grpc.py").read_text()
    )
    assert (out / "teamhoi" / "v1" / "__init__.py").exists()
