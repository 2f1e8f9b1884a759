"""Set-up shared by the integration modules, as fixtures (as in tests/conftest.py, a test
names the helper it uses as a parameter; no test module imports another).

- `redis_server` / `redis_url`: one private redis-server on a free port for a test module;
- `tiny_overrides`: the smoke preset shrunk for a run of real services and actors (a few
  seconds an iteration), as `--set` overrides; `tiny_cfg(out, team_sizes, iterations, **extra)`
  loads it (`extra`: more `key=value` overrides, applied last);
- `tiny_learner(settings, team_sizes, overrides, ppo, run_dir, limits)`: a started
  `LearnerService` around a tiny PPO network of the mover body's widths
  (`BODIES["mover"]`), its Redis URL and key prefix from `settings`;
- `self_signed_cert(directory, san)`: a TLS certificate and its key made by openssl (its own
  CA: a client trusts the certificate file itself), `san` its subjectAltName;
"""

from __future__ import annotations

import subprocess
from collections.abc import Sequence
from pathlib import Path

import pytest
import torch
from tiny_settings import TINY_AMP, TINY_NETWORK

from services.learner.server import LearnerService
from services.weights.redis_server import RedisServer
from services.wire.limits import InputLimits
from services.wire.settings import ServiceSettings
from teamhoi.config import TrainConfig, apply_override, load_config
from teamhoi.constants import BODIES
from teamhoi.nn.actor_critic import NetworkConfig
from teamhoi.rl.ppo import PPOConfig, PPOLearner

TINY_RUN = [
    "envs.tables=[square]",
    "envs.envs_per_group=1",
    "envs.episode_length=12",
    "ppo.horizon=4",
    "ppo.minibatch_size=8",
    "ppo.epochs=1",
    *TINY_NETWORK,
    "network.max_team_size=4",
    "torch_threads=1",
    *TINY_AMP,
]


@pytest.fixture(scope="module")
def redis_server():
    with RedisServer() as r:
        yield r


@pytest.fixture(scope="module")
def redis_url(redis_server):
    return redis_server.url


@pytest.fixture
def tiny_overrides() -> list[str]:
    return list(TINY_RUN)


def _tiny_cfg(out: str | Path, team_sizes: Sequence[int] = (1, 2), iterations: int = 1, **extra) -> TrainConfig:
    over = TINY_RUN + [f"envs.team_sizes={list(team_sizes)}", f"iterations={iterations}", f"output_dir={out}"]
    return load_config("smoke", overrides=over + [f"{k}={v}" for k, v in extra.items()])


@pytest.fixture
def tiny_cfg():
    return _tiny_cfg


def _tiny_learner(
    settings: ServiceSettings,
    team_sizes: Sequence[int] = (1, 2),
    overrides: Sequence[str] = (),
    ppo: PPOConfig | None = None,
    run_dir: str | Path | None = None,
    limits: InputLimits | None = None,
) -> LearnerService:
    """`overrides`: `key=value` on a default TrainConfig (no checkpoints unless one sets
    `checkpoint_interval`); `ppo`: the learner's PPOConfig (minibatch 64, one epoch)."""
    torch.manual_seed(0)
    net = NetworkConfig(
        proprio_dim=BODIES["mover"].proprio_dim,
        action_dim=BODIES["mover"].action_dim,
        token_dim=8,
        tokenizer_hidden=(8,),
        num_layers=2,
        heads=2,
        ffn_dim=8,
        head_hidden=(8,),
        max_team_size=4,
        init="torch",
        tokenizer_final_relu=False,
        obs_norm_parts=["proprio"],
    )
    cfg = TrainConfig()
    cfg.envs.body = "mover"  # the network's proprio width (observation bounds are the body's)
    cfg.envs.team_sizes = list(team_sizes)
    cfg.checkpoint_interval = 0
    for text in overrides:
        apply_override(cfg, text)
    learner = PPOLearner(net, ppo or PPOConfig(minibatch_size=64, epochs=1))
    return LearnerService(cfg, learner, settings, expected_actors=1, run_dir=run_dir, limits=limits).start()


@pytest.fixture
def tiny_learner():
    return _tiny_learner


def _self_signed_cert(directory: Path, san: str = "IP:127.0.0.1") -> tuple[Path, Path]:
    """(certificate, key) files in `directory`, made by openssl: self-signed (the certificate
    is its own CA), CN=localhost, subjectAltName `san`; skips the test without openssl."""
    cert, key = Path(directory) / "cert.pem", Path(directory) / "key.pem"
    cmd = ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert)]
    cmd += ["-days", "1", "-subj", "/CN=localhost", "-addext", f"subjectAltName={san}"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"openssl cannot make a test certificate: {r.stderr[-300:]}")
    return cert, key


@pytest.fixture
def self_signed_cert():
    return _self_signed_cert
