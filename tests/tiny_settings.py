"""Config overrides that shrink a preset for tests, importable as `tiny_settings` (tests/ is on
sys.path under pytest, as for `chunk_factory`): one copy of each shrink, so that a module
states only what it sets differently (its team sizes, horizon, epochs: what its check is about).

- `TINY_NETWORK`: a 16-wide, two-layer actor-critic (`network.*`; `network.max_team_size` is
  left to the module: it bounds the team sizes the module draws);
- `TINY_AMP`: small discriminators, replay and demo buffers, one epoch (`amp.*`);
- `TINY_TRAINER`: a trainer of a few seconds an iteration for bit-exactness checks (one
  table, two environments a group, 10-step episodes, horizon 6, two epochs of 16-sample
  minibatches, team sizes up to 3, no checkpoints, one thread); the module adds its team sizes;
- `set_args(overrides)`: the same overrides as a service or CLI process's `--set` arguments.
"""

from __future__ import annotations

from collections.abc import Iterable

TINY_NETWORK = [
    "network.tokenizer_hidden=[16]",
    "network.ffn_dim=16",
    "network.num_layers=2",
    "network.head_hidden=[16]",
    "network.token_dim=16",
]
TINY_AMP = [
    "amp.hidden_sizes=[32,16]",
    "amp.minibatch_size=16",
    "amp.epochs=1",
    "amp.replay_size=256",
    "amp.demo_buffer_size=256",
    "amp.demo_refresh=16",
    "amp.replay_keep_prob=0.5",
]
TINY_TRAINER = [
    "envs.team_size_share=null",
    "envs.tables=[square]",
    "envs.envs_per_group=2",
    "envs.episode_length=10",
    "ppo.horizon=6",
    "ppo.minibatch_size=16",
    "ppo.epochs=2",
    *TINY_NETWORK,
    "network.max_team_size=3",
    "checkpoint_interval=0",
    "torch_threads=1",
]


def set_args(overrides: Iterable[str]) -> list[str]:
    """`["--set", o]` for each override `o`, in order (later ones win, as on a command line)."""
    return [arg for text in overrides for arg in ("--set", text)]
