"""The trainer core (teamhoi.train.core): the one place the run's learners are built, each
model's initial weights drawn from its own generator (so build order does not matter)."""

from __future__ import annotations

from dataclasses import replace

import torch
from tiny_settings import TINY_NETWORK

from teamhoi.config import load_config
from teamhoi.train.core import RunShape, build_learners, model_seed

torch.set_num_threads(1)

SMALL = [
    *TINY_NETWORK,
    "network.max_team_size=4",
    "amp.hidden_sizes=[32,16]",
    "amp.replay_size=256",
    "amp.demo_buffer_size=256",
    "amp.demo_refresh=16",
]
SHAPE = RunShape(proprio_dim=223, action_dim=28, use_amp=True, groups=((1, "square", 2), (2, "square", 2)))


def _weights(ppo, disc) -> dict[str, torch.Tensor]:
    out = {f"ac.{k}": v.clone() for k, v in ppo.model.state_dict().items()}
    if disc is not None:
        out.update({f"d.{k}": v.clone() for k, v in disc.model.state_dict().items()})
    return out


def _equal(a: dict, b: dict, prefix: str = "") -> bool:
    keys = [k for k in a if k.startswith(prefix)]
    return bool(keys) and all(torch.equal(a[k], b[k]) for k in keys)


def test_initial_weights_depend_on_the_seed_only():
    cfg = load_config("smoke", overrides=SMALL + ["seed=4"])
    first = _weights(*build_learners(cfg, SHAPE, "cpu"))
    # Draws before the build (a host's sampler, a probe, another run) change nothing ...
    torch.manual_seed(99)
    torch.rand(10_000)
    again = _weights(*build_learners(cfg, SHAPE, "cpu"))
    assert first.keys() == again.keys() and _equal(first, again)
    # ... nor does whether the discriminators are built beside the actor-critic.
    no_amp = _weights(*build_learners(cfg, replace(SHAPE, use_amp=False), "cpu"))
    assert _equal(first, no_amp, "ac.")
    # Control: another seed gives other weights (the comparison can fail).
    other = _weights(*build_learners(load_config("smoke", overrides=SMALL + ["seed=5"]), SHAPE, "cpu"))
    assert not _equal(first, other, "ac.") and not _equal(first, other, "d.")


def test_the_build_leaves_the_global_stream_as_seeded():
    """Building the models does not consume the global torch stream: after build_learners it
    continues exactly as after seeding with the run's seed."""
    cfg = load_config("smoke", overrides=SMALL + ["seed=4"])
    build_learners(cfg, SHAPE, "cpu")
    after_build = torch.rand(5)
    torch.manual_seed(4)
    assert torch.equal(after_build, torch.rand(5))


def test_model_seeds_are_distinct_and_stable():
    seeds = {model_seed(s, name) for s in (0, 1, 2) for name in ("actor_critic", "discriminators")}
    assert len(seeds) == 6 and all(0 <= s < 2**63 for s in seeds)
    # Stable across processes and versions: pinned values (a run's initial weights, and so
    # `--seed` reproducibility across releases, depend on them; Python's salted hash() would
    # give another value in every process).
    assert model_seed(3, "actor_critic") == 7958025949903145447
    assert model_seed(0, "discriminators") == 4670878423222491263
