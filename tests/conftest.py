"""Helpers shared by several test modules, as fixtures (a test names the helper it uses as a
parameter; no test module imports another).

- `net_cfg(**kw)`: a small `NetworkConfig` (proprio 8, action 3, two layers) for learner tests;
- `make_chunks(model, team_sizes, T, E, seed, reward_fn)`: `RolloutChunk`s whose actions,
  log-probs and values come from `model`, as a sampler's would;
- `mover_scene(n, table, root_xy, yaw)`: one mover scene in MuJoCo after a reset write,
  `(model, MoverBatch, MjData, RawStateBuffers)` with the raw state read;
- `ray_session` / `ray_session_two_cpus`: a local Ray of one / two CPUs for a test module;
- `scrape(port)`: the text a service's Prometheus endpoint serves on loopback, and
  `metric(text, line_prefix)`: the value of the first exported line with that prefix (an
  AssertionError naming it when it is not exported).

Markers (pyproject.toml): `integration` (real Redis / gRPC / Ray on loopback), `slow` (long
trainings: left out of a plain `pytest` run, run by CI, `.ci/run`), `manual` (kept out of
CI, each with its reason).
"""

from __future__ import annotations

import os
import urllib.request

import numpy as np
import pytest

# The chunk factory is a plain module (tests/chunk_factory.py), not this conftest, so that the
# modules whose spawned replicas need it as a plain function import it by a name no other
# conftest shares (tests/integration/conftest.py is also `conftest`).
from chunk_factory import _make_chunks, _net_cfg  # noqa: E402


def _mover_scene(n, table, root_xy, yaw):
    import mujoco

    from teamhoi.sim.bodies import build_scene
    from teamhoi.sim.mover import MoverBatch
    from teamhoi.sim.raw_state import RawStateBuffers

    m = build_scene(n, table, "mover")
    b = MoverBatch.create(m, n, 1)
    d = mujoco.MjData(m)
    raw = RawStateBuffers(m, 1)
    b.write_reset(d, np.asarray(root_xy, float), np.asarray(yaw, float), np.array([0.0, 0.0, 0.85]))
    raw.read([d])
    return m, b, d, raw


@pytest.fixture
def net_cfg():
    return _net_cfg


@pytest.fixture
def make_chunks():
    return _make_chunks


@pytest.fixture
def mover_scene():
    return _mover_scene


def _scrape(port: int) -> str:
    return urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()


def _metric(text: str, line_prefix: str) -> float:
    for line in text.splitlines():
        if line.startswith(line_prefix):
            return float(line.rsplit(" ", 1)[1])
    raise AssertionError(f"{line_prefix} not exported")


@pytest.fixture
def scrape():
    return _scrape


@pytest.fixture
def metric():
    return _metric


def _local_ray(num_cpus: int):
    """A local Ray whose workers import this repository, as the launcher's own session does."""
    ray = pytest.importorskip("ray")
    import services.run.launcher as launcher

    os.environ["PYTHONPATH"] = os.pathsep.join([str(launcher.REPO_ROOT), os.environ.get("PYTHONPATH", "")])
    ray.init(num_cpus=num_cpus, include_dashboard=False, logging_level="WARNING")
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def ray_session():
    """A local Ray of one CPU for a test module."""
    yield from _local_ray(1)


@pytest.fixture(scope="module")
def ray_session_two_cpus():
    """A local Ray of two CPUs, for a module whose runs hold two actors at once."""
    yield from _local_ray(2)
