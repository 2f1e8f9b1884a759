"""Generate the Python protobuf / gRPC modules from `proto/teamhoi/v1/*.proto`.

Run by the install step (`scripts/setup.sh`): `python -m services.wire.build_proto`.
The output goes to `services/wire/proto_gen/` (git-ignored; never hand-edited).

protoc writes absolute imports named after the proto package (`from teamhoi.v1 import
tensor_pb2`), which would resolve to our *library* package `teamhoi`. The generated files
are therefore rewritten to import from `services.wire.proto_gen.teamhoi.v1`; the proto
package (and so every full message name on the wire) stays `teamhoi.v1`.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import grpc_tools
from grpc_tools import protoc  # install-time dependency (grpcio-tools)

REPO_ROOT = Path(__file__).resolve().parents[2]
PROTO_ROOT = REPO_ROOT / "proto"
OUT_ROOT = Path(__file__).resolve().parent / "proto_gen"
GEN_PACKAGE = "services.wire.proto_gen"

_IMPORT_RE = re.compile(r"^from teamhoi\.v1 import (\w+_pb2)", re.MULTILINE)


def proto_files() -> list[Path]:
    files = sorted((PROTO_ROOT / "teamhoi" / "v1").glob("*.proto"))
    if not files:
        raise FileNotFoundError(f"no .proto files under {PROTO_ROOT / 'teamhoi' / 'v1'}")
    return files


def _rewrite_imports(path: Path) -> None:
    text = path.read_text()
    new = _IMPORT_RE.sub(rf"from {GEN_PACKAGE}.teamhoi.v1 import \1", text)
    if new != text:
        path.write_text(new)


def build(out_root: Path = OUT_ROOT) -> list[Path]:
    """Run grpc_tools.protoc on every proto file; return the generated module paths."""
    out_root.mkdir(parents=True, exist_ok=True)
    include_std = Path(grpc_tools.__file__).resolve().parent / "_proto"
    files = proto_files()
    argv = [
        "grpc_tools.protoc",
        f"-I{PROTO_ROOT}",
        f"-I{include_std}",
        f"--python_out={out_root}",
        f"--pyi_out={out_root}",
        f"--grpc_python_out={out_root}",
        *[str(f.relative_to(PROTO_ROOT)) for f in files],
    ]
    # protoc resolves the relative proto paths against the -I roots.
    code = protoc.main(argv)
    if code != 0:
        raise RuntimeError(f"grpc_tools.protoc failed with exit code {code}: {' '.join(argv)}")
    # Package markers so `services.wire.proto_gen.teamhoi.v1` imports.
    for d in (out_root, out_root / "teamhoi", out_root / "teamhoi" / "v1"):
        (d / "__init__.py").touch()
    generated = sorted((out_root / "teamhoi" / "v1").glob("*_pb2*.py*"))
    for p in generated:
        _rewrite_imports(p)
    return generated


def main() -> int:
    generated = build()
    print(f"build_proto: generated {len(generated)} files in {OUT_ROOT.relative_to(REPO_ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
