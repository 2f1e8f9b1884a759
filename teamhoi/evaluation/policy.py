"""Policies that `teamhoi eval` can run: a trained checkpoint, or uniform random actions.

A checkpoint is H4b's training checkpoint (teamhoi/train/checkpoint.py): a torch file with
`config` (the TrainConfig as a dict) and `learner` (PPOLearner.state_dict(): `model`, the
ActorCritic weights and normalisers, and `network_config`). Only those entries are read, so
evaluation does not depend on the trainer's other state (environments, buffers). A run folder
resolves to its newest checkpoint.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from teamhoi.constants import goal_multiplier
from teamhoi.task.env_config import BodyOptions

log = logging.getLogger(__name__)


class EvalPolicy(Protocol):
    """What the evaluation loop needs of a policy."""

    label: str  # one line saying what is being evaluated (printed and written to JSON)

    def describe(self) -> dict[str, Any]: ...

    def check_compatible(self, team_size: int, proprio_dim: int, action_dim: int) -> None: ...

    def reseed(self, seed: int) -> None: ...

    def actions(self, obs: Any, team_size: int) -> np.ndarray:
        """(E, n, A) float32 actions in [-1, 1] for the environment's AgentObs."""
        ...


@dataclass
class RandomPolicy:
    """Uniform actions in [-1, 1]^A: a smoke-test / lower-bound baseline, NOT a trained policy."""

    action_dim: int
    seed: int = 0
    label: str = "RANDOM POLICY (uniform actions in [-1, 1]; a baseline, not a trained policy)"
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.reseed(self.seed)

    def reseed(self, seed: int) -> None:
        """Restart the action stream (each evaluation shard starts from its own seed)."""
        self._rng = np.random.default_rng([int(seed), 17])

    def describe(self) -> dict[str, Any]:
        return {"kind": "random", "label": self.label, "action_dim": self.action_dim, "seed": self.seed}

    def check_compatible(self, team_size: int, proprio_dim: int, action_dim: int) -> None:
        if action_dim != self.action_dim:
            raise ValueError(f"random policy built for action_dim {self.action_dim}, environment has {action_dim}")

    def actions(self, obs: Any, team_size: int) -> np.ndarray:
        e = obs.proprio.shape[0]
        return self._rng.uniform(-1.0, 1.0, size=(e, team_size, self.action_dim)).astype(np.float32)


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint file (`ckpt_*.pt` or `policy.safetensors`), or a run folder's newest
    checkpoint from its index (teamhoi.train.checkpoint_index.newest_checkpoint, any mode's
    run), else its `policy.safetensors`; clear errors otherwise."""
    from teamhoi.train.checkpoint import newest_checkpoint
    from teamhoi.train.policy_export import POLICY_FILE

    p = Path(path)
    if p.is_dir():
        found = newest_checkpoint(p)
        if found is None and (p / POLICY_FILE).is_file():
            return p / POLICY_FILE
        if found is None:
            raise FileNotFoundError(
                f"--checkpoint {p}: the folder holds no checkpoint (policy/ckpt_<iteration>.pt, or an "
                f"earlier layout's ckpt_<iteration>.pt, learner/ckpt_<iteration>.pt) and no {POLICY_FILE}"
            )
        return found.path
    if not p.is_file():
        raise FileNotFoundError(f"--checkpoint {p}: no such file or folder")
    return p


def _policy_as_checkpoint(path: Path) -> dict[str, Any]:
    """A `policy.safetensors` (+ policy.json) in the shape of a training checkpoint's parts
    that CheckpointPolicy reads (config, learner.model, learner.network_config)."""
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.train.policy_export import load_policy

    tensors, meta = load_policy(path)
    config = {
        "preset": meta.get("preset"),
        "envs": {
            "stage": meta["stage"],
            "body": meta["body"],
            "task_variant": meta["task_variant"],
            **meta.get("body_options", {}),  # absent in policies exported before body options existed
        },
    }
    return {
        "config": config,
        "iteration": meta.get("iteration", -1),
        "learner": {"model": tensors, "network_config": meta["network_config"]},
    }


class ModelPolicy:
    """An ActorCritic's actions, run on CPU (one forward pass per step for all E x n agents of
    an environment batch): its mean (`deterministic`) or a draw from its Gaussian. `noise`: the
    run's exploration noise for the draws (teamhoi.rl.exploration, e.g. team-correlated, as
    the sampler explores); None: i.i.d. standard-normal draws."""

    def __init__(self, model: Any, body: str, deterministic: bool = False, seed: int = 0, noise: Any = None):
        import torch  # deferred: PolicySpec and RandomPolicy serve without torch (services.evaluation.ray_pool)

        self.model, self.net_cfg, self.body = model, model.cfg, body
        self.deterministic, self.noise = bool(deterministic), noise
        self.generator = torch.Generator().manual_seed(int(seed))
        mode = "deterministic (mean actions)" if deterministic else "stochastic (Gaussian, fixed log-std)"
        self.label = f"{body} policy in memory, {mode}"

    def reseed(self, seed: int) -> None:
        """Restart the action-noise generator (each evaluation shard starts from its own seed)."""
        self.generator.manual_seed(int(seed))

    def describe(self) -> dict[str, Any]:
        return {"kind": "model", "label": self.label, "body": self.body, "deterministic": self.deterministic}

    def check_compatible(self, team_size: int, proprio_dim: int, action_dim: int) -> None:
        c = self.net_cfg
        if proprio_dim != c.proprio_dim or action_dim != c.action_dim:
            raise ValueError(
                f"checkpoint network has proprio {c.proprio_dim} / action {c.action_dim} dims, the "
                f"environment {proprio_dim} / {action_dim}: pick the --body it was trained with "
                f"({self.body})"
            )
        if c.uses_teammates and team_size > c.max_team_size:  # the network refuses wider inputs (prepare)
            raise ValueError(
                f"team size {team_size} exceeds the checkpoint's max_team_size {c.max_team_size} "
                f"({c.teammate_padding}-padded teammates): evaluate team sizes up to that"
            )

    def actions(self, obs: Any, team_size: int) -> np.ndarray:
        import torch  # deferred with the network (see __init__)

        from teamhoi.nn.actor_critic import pack_observations

        e = obs.proprio.shape[0]
        with torch.no_grad():
            inp = pack_observations([obs])
            noise = (
                None
                if self.deterministic or self.noise is None
                else self.noise.sample(inp, [(e, team_size)], self.net_cfg.action_dim, self.generator)
            )
            out = self.model.act(inp, generator=self.generator, deterministic=self.deterministic, noise=noise)
        a = out.actions.numpy().reshape(e, team_size, -1)
        return np.clip(a, -1.0, 1.0).astype(np.float32)


class CheckpointPolicy(ModelPolicy):
    """The ActorCritic of a training checkpoint (a `ModelPolicy` of its trained weights)."""

    def __init__(
        self,
        path: str | Path,
        deterministic: bool = False,
        seed: int = 0,
        torch_threads: int | None = None,
        last_iterate: bool = False,
        weights: str = "trained",
    ):
        # deferred: torch: heavy, loaded only where this runs (the module imports without it)
        import torch

        from teamhoi.nn.actor_critic import ActorCritic, NetworkConfig
        from teamhoi.train.checkpoint import evaluation_weights, load_checkpoint

        if torch_threads is not None:
            torch.set_num_threads(int(torch_threads))
        self.path = resolve_checkpoint(path)
        ckpt = (
            _policy_as_checkpoint(self.path)
            if self.path.suffix == ".safetensors"
            else load_checkpoint(self.path, map_location="cpu")
        )
        missing = [k for k in ("config", "learner") if k not in ckpt]
        if missing or "model" not in ckpt["learner"] or "network_config" not in ckpt["learner"]:
            raise ValueError(
                f"{self.path}: not a TeamHOI training checkpoint (needs config, learner.model and "
                f"learner.network_config; has {sorted(ckpt)})"
            )
        self.config: dict[str, Any] = ckpt["config"]
        self.iteration = int(ckpt.get("iteration", -1))
        self.net_cfg = NetworkConfig.from_dict(dict(ckpt["learner"]["network_config"]))
        self.model = ActorCritic(self.net_cfg)
        which = "last" if last_iterate else weights
        state_weights, self.weights_kind = evaluation_weights(ckpt, which)
        self.averaged = self.weights_kind == "averaged"
        selection = ckpt.get("selection") or {}
        if which == "last" and ckpt["learner"].get("average") is None and not selection.get("best_state"):
            log.info(
                "checkpoint %s has neither averaged nor selected weights: --last-iterate changes nothing", self.path
            )
        if which == "trained" and self.weights_kind != "selected" and selection.get("window"):
            log.info(
                "checkpoint %s selected no snapshot (no window with every team size and table): using %s weights",
                self.path,
                self.weights_kind,
            )
        selected_it = selection.get("best_iteration")
        if self.path.suffix == ".safetensors":  # the actor alone: no critic, no value normaliser
            missing, unexpected = self.model.load_state_dict(state_weights, strict=False)
            bad = [k for k in missing if not k.startswith(("critic.", "value_normalizer."))] + list(unexpected)
            if bad:
                raise ValueError(f"{self.path}: tensors {bad[:3]} do not fit the network of its policy.json")
        else:
            self.model.load_inference_state_dict(state_weights)
        self.model.eval()
        envs = self.config.get("envs", {})
        self.stage = str(envs.get("stage", "finetune"))
        self.body = str(envs.get("body", "humanoid"))
        self.body_options = BodyOptions.from_envs(envs)  # the body it was trained with
        # The goal multiplier is a stage setting, not saved with the weights (spec 4.3 / 9).
        self.model.goal_multiplier = goal_multiplier(self.stage)
        # CooHOI* checkpoints need the CooHOI* observations (designated point first); the run
        # config says so once it carries envs.task_variant, else the architecture implies it.
        self.task_variant = str(
            envs.get("task_variant", "coohoi_star" if self.net_cfg.architecture == "coohoi_star" else "teamhoi")
        )
        if "task_variant" not in envs:
            log.info(
                "checkpoint config has no envs.task_variant: using %r (network architecture %r)",
                self.task_variant,
                self.net_cfg.architecture,
            )
        super().__init__(self.model, self.body, deterministic, seed)
        mode = "deterministic (mean actions)" if deterministic else "stochastic (Gaussian, fixed log-std)"
        weights = {
            "selected": f"selected weights (best training window, iteration {selected_it})",
            "averaged": "averaged weights",
            "last": "last weights",
        }[self.weights_kind]
        self.label = (
            f"checkpoint {self.path} (iteration {self.iteration}, preset {self.config.get('preset', '?')}, "
            f"stage {self.stage}, architecture {self.net_cfg.architecture}, {weights}), {mode}"
        )

    def describe(self) -> dict[str, Any]:
        return {
            "kind": "checkpoint",
            "label": self.label,
            "path": str(self.path),
            "iteration": self.iteration,
            "preset": self.config.get("preset"),
            "stage": self.stage,
            "body": self.body,
            "body_options": self.body_options.as_dict(),
            "architecture": self.net_cfg.architecture,
            "teammate_padding": self.net_cfg.teammate_padding,
            "max_team_size": self.net_cfg.max_team_size,
            "task_variant": self.task_variant,
            "deterministic": self.deterministic,
            "averaged_weights": self.averaged,
            "weights": self.weights_kind,
        }


@dataclass(frozen=True)
class PolicySpec:
    """How to build a policy in another process (an evaluation worker): plain, picklable data.
    kind "random" (action_dim) or "checkpoint" (path, which must be readable where it is built)."""

    kind: str
    path: str | None = None
    action_dim: int = 0
    deterministic: bool = False
    weights: str = "trained"
    seed: int = 0

    def build(self) -> EvalPolicy:
        if self.kind == "random":
            return RandomPolicy(action_dim=self.action_dim, seed=self.seed)
        if self.kind == "checkpoint":
            return CheckpointPolicy(self.path, deterministic=self.deterministic, seed=self.seed, weights=self.weights)
        raise ValueError(f"PolicySpec.kind must be 'random' or 'checkpoint', got {self.kind!r}")
