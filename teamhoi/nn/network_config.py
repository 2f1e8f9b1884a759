"""The actor-critic's schema (spec 7; CooHOI*: spec 11): declared once here, used by the run
config (teamhoi.config composes it as `TrainConfig.network`) and by the network
(`teamhoi.nn.actor_critic.ActorCritic`), and stored in every checkpoint.

The section's keys are the architecture of spec 7; six more fields are `derived` (not keys):
the body's `proprio_dim` / `action_dim`, the stage's `goal_multiplier`, PPO's value-normaliser
switches and `mirror_symmetry` (not in the spec: the run config's `shaping.mirror_symmetry`).
`NetworkConfig.from_config` is the one builder that fills them in
(teamhoi.rl.rollout.network_config calls it with a run config's values).

Checkpoints (`learner.network_config`) and policy.json keep the form they have always had
(`to_dict` / `from_dict`): every field, with `mirror_symmetry` stored as the name of the
mirror map's body ('none' / 'mover'); a stored dict written before a field existed gets the
value its network was built with (`STORED_DEFAULTS`).

Torch-free (teamhoi.nn.mirror is imported only to check a mirror map's dimensions), so that
building and validating a run config stays light.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from teamhoi.constants import BODIES, HUMANOID_PROPRIO_DIM, OBS_PARTS
from teamhoi.schema import ConfigError, validate_fields, with_run_values
from teamhoi.schema import config_field as _f

ARCHITECTURES: tuple[str, ...] = ("teamhoi", "coohoi_star")
TEAMMATE_PADDINGS: tuple[str, ...] = ("mask", "zero")
INITS: tuple[str, ...] = ("reference", "torch")
# The one registered body with a left-right reflection (BodyKind.mirror, teamhoi.nn.mirror):
# a network config does not name its body, so a stored one names this body, or "none". A
# second mirrored body needs the network's body in its config first.
_MIRRORED = [k for k, b in BODIES.items() if b.mirror is not None]
if len(_MIRRORED) != 1:
    raise ImportError(f"network.mirror_symmetry assumes one mirrored body; teamhoi.constants.BODIES has {_MIRRORED}")
MIRROR_BODY = _MIRRORED[0]
STORED_MIRROR = {"none": False, MIRROR_BODY: True}
# Values of the fields a stored network config may lack (written before the field existed):
# the defaults its network was built with then. Every other field's default is unchanged.
STORED_DEFAULTS: dict[str, Any] = {
    "proprio_dim": HUMANOID_PROPRIO_DIM,
    "action_dim": 28,
    "obs_norm_parts": ["proprio"],
    "tokenizer_final_relu": False,
    "init": "torch",
}


@dataclass
class NetworkConfig:
    """The `network` section of the run config and the settings of `ActorCritic` (spec 7, 11).

    Defaults are the method's (spec 7 / the reference). The derived fields are set by
    `from_config` for a run; code that builds a network directly gives them itself.
    """

    architecture: str = _f(
        "teamhoi",
        choices=ARCHITECTURES,
        help="'teamhoi': S C S C S C with teammate tokens (spec 7); 'coohoi_star': "
        "self-attention only, no teammate tokens (spec 11)",
    )
    token_dim: int = _f(64, min=1, max=4096, help="token width (spec 7: 64)")
    tokenizer_hidden: list[int] = _f(
        factory=lambda: [256, 128],
        item_min=1,
        item_max=65536,
        help="hidden widths of every tokeniser MLP (spec 7: 256-128)",
    )
    heads: int = _f(2, min=1, max=64, help="attention heads (spec 7: 2); must divide token_dim")
    ffn_dim: int = _f(512, min=1, max=65536, help="attention-block feed-forward width (spec 7: 512)")
    num_layers: int = _f(6, min=1, max=64, help="attention layers, alternating S, C (spec 7: 6 = three S/C stacks)")
    head_hidden: list[int] = _f(
        factory=lambda: [1024, 512],
        item_min=1,
        item_max=65536,
        help="actor / critic head MLP widths (spec 7: 1024-512)",
    )
    log_std: float = _f(-2.9, min=-20.0, max=2.0, help="fixed Gaussian log-std of the actor (spec 7: -2.9)")
    teammate_padding: str = _f(
        "zero",
        choices=TEAMMATE_PADDINGS,
        help="variable team size (spec 7): key-padding mask, or zero-pad teammate "
        "tokens up to max_team_size - 1 and attend them (the reference)",
    )
    max_team_size: int = _f(
        8,
        min=1,
        max=64,
        help="largest team the network accepts; 'zero' mode pads to it (>= every trained and evaluated team size)",
    )
    obs_norm_parts: list[str] = _f(
        factory=lambda: ["proprio", "object", "goal"],
        item_choices=OBS_PARTS,
        help="observation parts with running mean/std normalisation (spec 4: the "
        "reference normalises proprioception + object + goal, its 427 entries)",
    )
    tokenizer_final_relu: bool = _f(
        True,
        help="a ReLU after each tokeniser's last (token_dim) layer too (spec 7 / rl_games, "
        "which builds an activation after every layer); false = that layer linear",
    )
    init: str = _f(
        "reference",
        choices=INITS,
        help="'reference' (spec 7, teamhoi_transformer.py / composer.py): the tokenisers' and heads' "
        "biases start at 0 (weights torch's default), the attention projections as "
        "torch.nn.MultiheadAttention's (Xavier-uniform q/k/v, zero biases) and the critic's action "
        "token at 0; 'torch': torch's default init everywhere",
    )
    obs_norm_clip: float = _f(5.0, min=0.0, max=1e6, help="clip of normalised observations (rl_games: 5)")
    # Derived: set by from_config for a run (not keys of the section).
    mirror_symmetry: bool = _f(
        False,
        derived=True,
        help="make the actor mirror-equivariant and the critic mirror-invariant by "
        "construction (left-right reflection of the scene, teamhoi.nn.mirror; "
        "not in the spec); mover body only: from shaping.mirror_symmetry",
    )
    proprio_dim: int | None = _f(
        None,
        min=1,
        max=1 << 16,
        derived=True,
        help="proprioception width of the body (223 for the humanoid; the mover's is "
        "smaller): from the environment; null until built",
    )
    action_dim: int | None = _f(
        None,
        min=1,
        max=1 << 16,
        derived=True,
        help="action width of the body (28 for the humanoid): from the environment; null until built",
    )
    goal_multiplier: float = _f(
        1.0,
        min=0.0,
        max=1e3,
        derived=True,
        help="scale of the goal token (spec 4.3 / 9: 0 in stage 1, 1 otherwise): from envs.stage",
    )
    value_norm: bool = _f(
        True, derived=True, help="running normalisation of the critic's targets: from ppo.value_normalization"
    )
    value_norm_clip: float | None = _f(
        None,
        min=1e-6,
        max=1e6,
        derived=True,
        help="clamp of normalised value targets: from ppo.value_norm_clip; null = none",
    )

    def __post_init__(self) -> None:
        # Widths and parts given as tuples (code, old checkpoints) are the declared lists.
        for name in ("tokenizer_hidden", "head_hidden", "obs_norm_parts"):
            value = getattr(self, name)
            if isinstance(value, tuple):
                setattr(self, name, list(value))
        self.validate()

    def validate(self) -> NetworkConfig:
        validate_fields(self, "network.")
        if self.token_dim % self.heads:
            raise ConfigError(f"network.heads: {self.heads} must divide network.token_dim={self.token_dim}")
        if self.mirror_symmetry and self.proprio_dim is not None and self.action_dim is not None:
            # deferred: torch: heavy, loaded only where this runs (the module imports without it)
            from teamhoi.nn.mirror import ObservationMirror  # torch: only for a built network's config

            try:
                ObservationMirror(MIRROR_BODY, self.proprio_dim, self.action_dim)  # checks the dims
            except ValueError as err:
                raise ConfigError(f"network.mirror_symmetry: {err}") from None
        return self

    def require_dims(self) -> None:
        """ValueError unless the body's dimensions are set (a network needs them)."""
        if self.proprio_dim is None or self.action_dim is None:
            raise ValueError(
                f"NetworkConfig: proprio_dim / action_dim are {self.proprio_dim} / {self.action_dim}; "
                "a network needs the body's (NetworkConfig.from_config, or give them)"
            )

    @property
    def layer_kinds(self) -> tuple[str, ...]:
        if self.architecture == "coohoi_star":
            return ("S",) * self.num_layers  # spec 11: cross-attention replaced by self-attention
        return tuple("S" if i % 2 == 0 else "C" for i in range(self.num_layers))

    @property
    def uses_teammates(self) -> bool:
        return self.architecture == "teamhoi"

    @property
    def max_teammates(self) -> int:
        return self.max_team_size - 1

    @classmethod
    def from_config(cls, section: NetworkConfig, *, obs_normalization: bool = True, **derived: Any) -> NetworkConfig:
        """The network of a run: a run config's `network` section with the derived fields set,
        e.g. `NetworkConfig.from_config(cfg.network, proprio_dim=P, action_dim=A,
        goal_multiplier=goal_multiplier(cfg.envs.stage), value_norm=cfg.ppo.value_normalization,
        value_norm_clip=cfg.ppo.value_norm_clip, obs_normalization=cfg.ppo.obs_normalization)`;
        `obs_normalization` False normalises no part (ppo.obs_normalization is the switch,
        network.obs_norm_parts the choice of parts)."""
        built = with_run_values(cls, section, **derived)
        if not obs_normalization:
            built = dataclasses.replace(built, obs_norm_parts=[])
        return built

    def to_dict(self) -> dict[str, Any]:
        """The stored form (checkpoint `learner.network_config`, policy.json): every field, the
        mirror as its body's name."""
        out = dataclasses.asdict(self)
        out["mirror_symmetry"] = MIRROR_BODY if self.mirror_symmetry else "none"
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NetworkConfig:
        """A stored network config (`to_dict`, or the fields as a dict); a field it lacks gets
        `STORED_DEFAULTS`' value (the default of the time), an unknown one is an error."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"NetworkConfig: unknown field(s) {unknown}; allowed {sorted(known)}")
        kw = {**STORED_DEFAULTS, **d}
        mirror = kw.get("mirror_symmetry", False)
        if isinstance(mirror, str):
            if mirror not in STORED_MIRROR:
                raise ConfigError(
                    f"network.mirror_symmetry: {mirror!r} is not allowed; allowed values: "
                    + ", ".join(repr(m) for m in (*STORED_MIRROR, True, False))
                )
            kw["mirror_symmetry"] = STORED_MIRROR[mirror]
        return cls(**kw)
