"""`teamhoi bench ingest` end to end on a tiny chunk: real learner and discriminator
services (stub updates) in their own processes, a private redis-server, asyncio fake actors
and the bare gRPC server of the transport floor, all on 127.0.0.1 (issue 36)."""

import argparse
import re

import pytest

from teamhoi.bench import ingest as bench_ingest

pytestmark = pytest.mark.integration


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench_ingest.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_bench_ingest_tiny(capsys):
    tiny = ["--preset", "smoke", "--team-size", "2", "--envs", "1", "--horizon", "4", "--spread-s", "0.1"]
    assert bench_ingest.run(_args(*tiny, "--fake-actors", "2,3", "--rounds", "1", "--time-limit-s", "120")) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    floor = re.fullmatch(
        r"transport: a bare gRPC server receiving the same messages \(no decode, no servicer\): "
        r"learner (\d+\.\d\d) us/agent-step, discriminator (\d+\.\d\d)",
        lines[1],
    )
    assert floor, lines[1]
    rows = [ln.split() for ln in lines if re.match(r"\s+[23]\s+1\s", ln)]
    assert [r[0] for r in rows] == ["2", "3"]
    for r in rows:
        learner, discriminator = float(r[2]), float(r[4])
        # a service receives the same message and then decodes it: never below the bare receive
        assert learner > float(floor[1]) > 0 and discriminator > float(floor[2]) > 0, (r, floor.groups())
    assert re.fullmatch(
        r"ingest: 3 actors \d+\.\d\d us/agent-step \(2 actors \d+\.\d\d\), p99 submit \d+ ms", lines[-1]
    )


def test_bench_ingest_refuses_bad_counts():
    with pytest.raises(SystemExit):
        _args("--fake-actors", "0,4")
