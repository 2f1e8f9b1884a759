"""The trainer core: the learners of one run, built in one place, and what one update does.

Every host of the method drives the same core (docs/INTERFACES.md, "The update"):

- `teamhoi.train.single_process.SingleProcessTrainer`: sampler and core in one process;
- `teamhoi.train.pipelined.PipelinedTrainer`: the sampler in a child process, the core here;
- the learner / discriminator services (`services.update.learners.build_run_learners`):
  `build_learners` and the callbacks, the update called from the gRPC service's loop.

The learner component is two parts: `PolicyLearning` (the PPO learner and the trainer
callbacks) and `DiscriminatorLearning` (the AMP discriminators). The core composes both; the
learner service hosts the first and the discriminator service the second, with the same
update, the same state dicts (checkpoint parts, rollback snapshots) and the same log names
(`update_metrics`): local, pipelined and service modes differ only in how chunks and
weights travel.

    shape   = RunShape.of_sampler(sampler)          # or RunShape.probe(cfg)
    core    = TrainerCore(cfg, shape)               # learners + callbacks, built once
    metrics = core.learn(sampler.collect())         # PPO (+ AMP) update, callbacks, counters
    state   = core.state_dict(sampler_state)        # checkpoint content
    core.load_learners(state); core.load_counters(state)   # resume (sampler state between)

`build_learners` is the only function that creates the run's trainable networks, so the
initial weights of every mode come from the same code with the same seed (the
single-process run is the reference the services must match).
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import logging
import random
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from teamhoi.config import TrainConfig
from teamhoi.motion.dataset import MotionDataset
from teamhoi.rl.amp import DiscriminatorLearner, windows_of_chunks
from teamhoi.rl.amp_config import AMPConfig
from teamhoi.rl.ppo import PPOLearner
from teamhoi.train import checkpoint as ckpt
from teamhoi.train.callbacks import (
    SnapshotSelection,
    UpdateEvent,
    build_callbacks,
    callback_states,
    load_callback_states,
    run_callbacks,
    selected_snapshot,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunShape:
    """What the learners need to know about a run's environments."""

    proprio_dim: int
    action_dim: int
    use_amp: bool  # AMP discriminators are trained (humanoid body with amp.enabled)
    groups: tuple[tuple[int, str, int], ...]  # (team_size, table, num_envs) per env group

    @classmethod
    def of_sampler(cls, sampler) -> RunShape:
        return cls(
            int(sampler.obs_dims.proprio),
            int(sampler.action_dim),
            bool(sampler.use_amp),
            tuple((int(g.team_size), str(g.table), int(g.num_envs)) for g in sampler.groups),
        )

    @classmethod
    def probe(cls, cfg: TrainConfig) -> RunShape:
        """The shape of `cfg`'s run read from a one-environment-per-group sampler (hosts that
        hold no sampler: the services); the group sizes are the config's."""
        # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
        from teamhoi.rl.rollout import Sampler, group_specs

        probe = Sampler(cfg, num_envs=1)
        shape = cls.of_sampler(probe)
        del probe
        return cls(
            shape.proprio_dim,
            shape.action_dim,
            shape.use_amp,
            tuple((g.team_size, g.table, g.num_envs) for g in group_specs(cfg)),
        )

    @property
    def selection_groups(self) -> list[tuple[int, str]]:
        return [(n, t) for n, t, _ in self.groups]


def seed_everything(seed: int) -> None:
    """Seed the global RNGs (python, numpy legacy, torch)."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def ppo_learner_config(cfg: TrainConfig, device: str):
    """The PPO learner's PPOConfig: the run's PPO section with the advantage normalisation,
    device, seed and the step of the whole learner (`TrainConfig.ppo_step_minibatch`)."""
    from teamhoi.rl.ppo_config import PPOConfig

    return PPOConfig.from_config(
        cfg.ppo,
        advantage_norm=cfg.advantage_norm,
        device=device,
        seed=cfg.seed,
        step_minibatch_size=cfg.ppo_step_minibatch(),
    )


def build_ppo_learner(cfg: TrainConfig, model, device: str):
    """The PPOLearner of the run (`ppo_learner_config`)."""

    return PPOLearner(model.cfg, ppo_learner_config(cfg, device), model=model)


def build_discriminator_learner(cfg: TrainConfig, device: str):
    """The DiscriminatorLearner: D_full on the far-table set, D_masked on the near-table set
    of the stage (spec 6 / 9), demo windows drawn from the motion datasets."""

    far = MotionDataset.from_yaml(cfg.motion_path(cfg.amp.far_motions))
    near = MotionDataset.from_yaml(cfg.motion_path(cfg.amp.near_motions))
    # The per-PPO-minibatch schedule (spec 6 / 8) follows the PPO section's minibatching.
    # The replay holds amp.replay_size environment rows of the run's mean team size.
    dcfg = AMPConfig.from_config(
        cfg.amp,
        ppo=ppo_learner_config(cfg, device),
        agents_per_row=cfg.envs.agents_per_row(),
        device=device,
        seed=cfg.seed,
    )
    return DiscriminatorLearner(dcfg, demo_full=far.sample_windows, demo_masked=near.sample_windows)


def model_seed(run_seed: int, name: str) -> int:
    """The seed of one model's initial weights, derived from the run's seed and the model's
    name (a 63-bit slice of sha256("<run seed>/<name>")): distinct models get independent
    streams, and no model's weights depend on what was drawn before it."""
    digest = hashlib.sha256(f"{int(run_seed)}/{name}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & ((1 << 63) - 1)


@contextlib.contextmanager
def own_generator(run_seed: int, name: str):
    """Build a model inside this block to draw its initial weights from its own generator:
    torch's global CPU generator is forked (its state is restored on exit, so the caller's
    stream is untouched) and seeded with `model_seed(run_seed, name)`. torch's layers draw
    their initialisation from the global generator, hence the fork rather than a
    `torch.Generator` passed to every layer."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(model_seed(run_seed, name))
        yield


def build_learners(cfg: TrainConfig, shape: RunShape, device: str):
    """(PPOLearner, DiscriminatorLearner or None) of the run, with their initial weights.

    Each model draws its initial weights from its own generator seeded from the run's seed
    and the model's name, so the weights do not depend on the order in which the models are
    built, nor on anything built before them (a host's sampler, a probe, another run in the
    same process): every host gets the same v0 from the same seed. The global RNGs are
    seeded too, for anything else that draws from them."""
    # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.rl.rollout import build_actor_critic

    seed_everything(cfg.seed)
    with own_generator(cfg.seed, "actor_critic"):
        model = build_actor_critic(cfg, shape.proprio_dim, shape.action_dim)
    ppo = build_ppo_learner(cfg, model, device)
    disc = None
    if shape.use_amp:
        with own_generator(cfg.seed, "discriminators"):
            disc = build_discriminator_learner(cfg, device)
    return ppo, disc


def discriminator_metrics(flat: dict[str, float]) -> dict[str, float]:
    """Discriminator stats -> log metrics. A discriminator that took no step this update
    (D_full when no agent window was far from the table) reports NaN losses by design;
    those are logged under `disc/` only, so the finiteness check sees real losses only."""
    out = {}
    for k, v in flat.items():
        name = k.split("/", 1)[1]
        which = "full" if name.endswith("_full") else "masked" if name.endswith("_masked") else None
        trained = which is None or flat.get(f"disc/steps_{which}", 1.0) > 0
        if "loss" in name and trained:
            out[f"loss/disc_{name}"] = float(v)
        else:
            out[k] = float(v)
    return out


def loss_prefixed(flat: dict[str, float]) -> dict[str, float]:
    """Learner stats -> log metrics: `<section>/<x>_loss` becomes `loss/<section>_<x>_loss` so
    every loss is found under `loss/` (checked for finiteness each iteration); the rest is kept."""
    out = {}
    for k, v in flat.items():
        sec, _, name = k.partition("/")
        if "loss" in name and "/" not in name:
            out[f"loss/{sec}_{name}"] = float(v)
        else:
            out[k] = float(v)
    return out


def policy_update(learner, chunks, progress: float) -> tuple[Any, dict[str, float]]:
    """One PPO update at `progress` of the run (learning-rate / clip / log-std schedules);
    returns (PPOStats, the update's `ppo/*` scalars). Every host calls this."""
    lr = learner.set_progress(progress)
    stats = learner.update(chunks)
    flat = stats.to_flat_dict("ppo/")
    flat["ppo/learning_rate"] = lr
    flat["ppo/clip"] = float(learner.clip)  # the clip epsilon of this update (ppo.clip_final schedule)
    flat["ppo/log_std"] = float(learner.model.log_std)  # the std the next batch is collected with
    return stats, flat


def update_metrics(ppo: dict[str, float] | None = None, disc: dict[str, float] | None = None) -> dict[str, float]:
    """The log names of one update's learner statistics, in every mode (the trainers'
    `TrainerCore.learn`, the service launcher's records): `ppo/*` through `loss_prefixed`,
    `disc/*` through `discriminator_metrics` (a discriminator that took no step keeps its NaN
    losses under `disc/`, out of the finiteness check)."""
    out = loss_prefixed(ppo) if ppo else {}
    if disc:
        out.update(discriminator_metrics(disc))
    return out


class PolicyLearning:
    """The policy half of a run's learner component: the PPO learner and the trainer
    callbacks that follow its updates (snapshot selection, policy averaging). The trainer
    core hosts it beside the discriminators; the learner service hosts it alone. Its state
    is the checkpoint's `learner` entry and the callbacks' entries (`state_dict`)."""

    def __init__(self, learner, callbacks: list | None = None):
        self.learner = learner
        self.callbacks = list(callbacks or [])

    def update(self, chunks, progress: float) -> tuple[Any, dict[str, float]]:
        """One PPO update (`policy_update`): (PPOStats, its `ppo/*` scalars)."""
        return policy_update(self.learner, chunks, progress)

    def after_update(self, iteration: int, episode_ends: dict[tuple[int, str], list[float]]) -> dict[str, float]:
        """The callbacks of update `iteration`; `episode_ends`: the batch's finished
        episodes' r_form per (team size, table) (`SampleResult.final_r_form`)."""
        return run_callbacks(self.callbacks, UpdateEvent(iteration, self.learner, episode_ends))

    def state_dict(self) -> dict[str, Any]:
        return {"learner": self.learner.state_dict(), **callback_states(self.callbacks)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.learner.load_state_dict(state["learner"])
        load_callback_states(self.callbacks, state)

    def snapshot(self) -> dict[str, Any]:
        """A detached copy of the state (`restore` rolls an update back to it)."""
        return copy.deepcopy(self.state_dict())

    def restore(self, snap: dict[str, Any]) -> None:
        self.load_state_dict(snap)


class DiscriminatorLearning:
    """The discriminator half of a run's learner component: the AMP discriminators (spec 6).
    The trainer core hosts it beside the policy; the discriminator service hosts it alone.
    Its state is the checkpoint's `discriminators` entry."""

    def __init__(self, disc):
        self.disc = disc

    def update(self, chunks) -> tuple[Any, dict[str, float]]:
        """One update on the AMP windows of `chunks` (anything with `amp_windows` and
        `np_dist_windows`: rollout chunks, or the windows the service receives):
        (DiscriminatorStats, its `disc/*` scalars)."""

        # `disc.update` itself: a learner group's leader (services.update.learner_group)
        # stands in for the learner there and shards the windows to its followers.
        stats = self.disc.update(*windows_of_chunks(chunks))
        return stats, stats.to_flat_dict("disc/")

    def state_dict(self, include_buffers: bool = True) -> dict[str, Any]:
        return {"discriminators": self.disc.state_dict(include_buffers=include_buffers)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("discriminators") is None:
            raise ValueError("checkpoint has no discriminator state but this config trains AMP")
        self.disc.load_state_dict(state["discriminators"])

    def snapshot(self) -> dict[str, Any]:
        """Networks, optimisers and RNGs, detached. Not the replay and demo buffers (up to
        ~2 GB at paper size): they are data the update reads, and a rolled-back update's
        windows passed the codec's bounds."""
        return copy.deepcopy(self.state_dict(include_buffers=False))

    def restore(self, snap: dict[str, Any]) -> None:
        self.load_state_dict(snap)


class TrainerCore:
    """The learners, callbacks and counters of one run; hosts feed it `SampleResult`s."""

    def __init__(self, cfg: TrainConfig, shape: RunShape):
        self.cfg = cfg
        self.shape = shape
        self.device = cfg.resolved_device()
        self.learner, self.disc = build_learners(cfg, shape, self.device)
        self.callbacks = build_callbacks(cfg, shape.selection_groups)
        # The learner component, composed as the services compose it (one part each).
        self.policy = PolicyLearning(self.learner, self.callbacks)
        self.discriminator = DiscriminatorLearning(self.disc) if self.disc is not None else None
        self.iteration_count = 0
        self.samples = 0
        # Fraction of the run done, for the schedules; None: iteration / cfg.iterations.
        # `bench mover-formation` sets it from its wall-clock budget.
        self.progress: float | None = None

    # ------------------------------------------------------------------ versions
    @property
    def policy_version(self) -> int:
        return int(self.learner.policy_version)

    @property
    def discriminator_version(self) -> int:
        return int(self.disc.discriminator_version) if self.disc is not None else 0

    def run_progress(self) -> float:
        """Fraction of the run done before this iteration: `progress` when set, else
        iteration_count / cfg.iterations (deterministic, so resume stays bit-exact)."""
        if self.progress is not None:
            return float(self.progress)
        return self.iteration_count / max(1, self.cfg.iterations)

    def weights(self) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor] | None]:
        """(policy inference weights, discriminator weights or None): what samplers load."""
        return self.learner.inference_state_dict(), self.disc.inference_state_dict() if self.disc is not None else None

    # ------------------------------------------------------------------ one update
    def learn(self, result) -> dict[str, Any]:
        """One PPO update (and discriminator update, when AMP is on) on a `SampleResult`, then
        the callbacks; advances the counters. Returns the sampler's metrics plus the
        learners' and callbacks' (and `iteration`, `samples`, versions)."""
        metrics: dict[str, Any] = dict(result.metrics)
        _, flat = self.policy.update(result.chunks, self.run_progress())
        metrics.update(update_metrics(ppo=flat))
        if self.discriminator is not None:
            _, disc_flat = self.discriminator.update(result.chunks)
            metrics.update(update_metrics(disc=disc_flat))
        self.iteration_count += 1
        self.samples += result.agent_steps
        metrics.update(self.policy.after_update(self.iteration_count, result.final_r_form))
        metrics.update(
            {
                "iteration": self.iteration_count,
                "samples": self.samples,
                "policy_version": self.policy_version,
                "discriminator_version": self.discriminator_version,
            }
        )
        return metrics

    def trained_weights(self) -> tuple[dict[str, Any], str]:
        """(weights, kind): the run's product. The selected snapshot when one was kept, else
        the learner's evaluation weights (the average when kept, else the last); kind as
        `teamhoi.train.checkpoint.evaluation_weights`."""
        selected = selected_snapshot(self.callbacks)
        if selected is not None:
            return selected, "selected"
        return self.learner.evaluation_state_dict(), "averaged" if self.learner.average is not None else "last"

    # ------------------------------------------------------------------ state
    def state_dict(self, sampler_state: Any) -> dict[str, Any]:
        """A trainer checkpoint's content (`teamhoi.train.checkpoint`'s schema): a policy
        checkpoint's (config, counters, `learner` and the callbacks' parts, the sampler and
        the global RNG states) with the `discriminators` beside them, which
        `checkpoint.save_trainer_checkpoint` writes as the discriminator checkpoint
        (`iteration` is added on save)."""
        parts: dict[str, Any] = {
            "selection": None,
            **self.policy.state_dict(),
            "discriminators": self.disc.state_dict() if self.disc is not None else None,
            "sampler": sampler_state,
        }
        state = ckpt.checkpoint_state(
            "policy", self.cfg.to_dict(), {"updates": self.iteration_count, "samples": self.samples}, parts
        )
        state["rng"] = ckpt.capture_rng_state()
        return state

    def load_learners(self, state: dict[str, Any]) -> None:
        """Restore the PPO learner and, when AMP is on, the discriminators."""
        self.learner.load_state_dict(state["learner"])
        if self.discriminator is not None:
            self.discriminator.load_state_dict(state)

    def load_counters(self, state: dict[str, Any]) -> None:
        """Restore the counters, the callbacks' states and the global RNG states (last)."""
        self.samples = int(state["counters"]["samples"])
        self.iteration_count = int(state["iteration"])
        load_callback_states(self.callbacks, state)
        ckpt.restore_rng_state(state["rng"])

    def save(self, run_dir, sampler_state: Any):
        return ckpt.save_trainer_checkpoint(
            run_dir, self.iteration_count, self.state_dict(sampler_state), keep=self.cfg.keep_checkpoints
        )


class CoreHost:
    """What the trainer hosts share: the core's learners, counters and product, by name
    (`trainer.learner`, `trainer.iteration_count`, ...), so that code driving either host
    (the training loop, `bench mover-formation`, tests) sees one interface."""

    core: TrainerCore

    @property
    def cfg(self) -> TrainConfig:
        return self.core.cfg

    @property
    def device(self) -> str:
        return self.core.device

    @property
    def learner(self):
        return self.core.learner

    @property
    def disc(self):
        return self.core.disc

    @property
    def iteration_count(self) -> int:
        return self.core.iteration_count

    @property
    def samples(self) -> int:
        return self.core.samples

    @property
    def progress(self) -> float | None:
        return self.core.progress

    @progress.setter
    def progress(self, value: float | None) -> None:
        self.core.progress = value

    @property
    def policy_version(self) -> int:
        return self.core.policy_version

    @property
    def discriminator_version(self) -> int:
        return self.core.discriminator_version

    @property
    def groups(self) -> list[tuple[int, str, int]]:
        return list(self.core.shape.groups)

    @property
    def selector(self):
        """The run's `BestPolicySelector` (select_best_window > 0), else None."""

        return next((cb.selector for cb in self.core.callbacks if isinstance(cb, SnapshotSelection)), None)

    def trained_weights(self) -> tuple[dict[str, Any], str]:
        return self.core.trained_weights()

    def sync_sampler(self) -> None:
        """Hand the newest weights to the sampler (before the next collect)."""
        raise NotImplementedError


def iteration_timing(agent_steps: int, t_collect: float, dt: float) -> dict[str, float]:
    """Throughput and timing of one iteration of a host."""
    return {
        "samples_per_second": agent_steps / max(dt, 1e-9),
        "collect_samples_per_second": agent_steps / max(t_collect, 1e-9),
        "time/collect_s": t_collect,
        "time/iteration_s": dt,
    }
