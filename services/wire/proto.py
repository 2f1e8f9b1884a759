"""One import point for the generated protobuf / gRPC modules.

They are built by `python -m services.wire.build_proto` (the install step). If they are
missing we say exactly how to build them instead of failing with a bare ImportError.
"""

from __future__ import annotations

try:
    from services.wire.proto_gen.teamhoi.v1 import service_pb2, service_pb2_grpc, tensor_pb2, trajectory_pb2
except ImportError as exc:  # pragma: no cover - only on a tree where the install step was skipped
    raise ImportError(
        "generated gRPC modules not found in services/wire/proto_gen; "
        "run `python -m services.wire.build_proto` (scripts/setup.sh does this)"
    ) from exc

__all__ = ["service_pb2", "service_pb2_grpc", "tensor_pb2", "trajectory_pb2"]
