"""The sampler: env groups + an inference copy of the policy + a discriminator snapshot ->
one `RolloutChunk` per env group per iteration (docs/ARCHITECTURE.md "Data flow";
docs/INTERFACES.md "Sampler -> update").

Used unchanged by the single-process trainer (`teamhoi.train.single_process`) and by the
Ray rollout actor (services/actor), which only moves weights in and chunks out: no Ray,
sockets or files here.

Environment groups: one `CarryEnv` per (team size, table) of the config, each with
`envs.envs_per_group` environments. Every control step all agents of all groups are
evaluated in ONE batched forward pass (teammate tokens padded to the largest team in the
batch with a key-padding mask, or zero-padded to `network.max_team_size` in "zero" mode,
spec 7), then actions are split back and each group is stepped.

One control step of `collect()`: `_infer` (one forward of the actor; the exploration noise of
`teamhoi.rl.exploration`), `_act` (record inputs, step the environments), the truncation
values, `_record_outcome` per group. After the last step, the horizon passes: the critic
(`_horizon_values`: every step's V(s_t) and the bootstrap values; with `ppo.values_from`
'learner' only the bootstrap values, the learner evaluates the rest once per update and the
chunks' values are zeros) and the discriminators (`_horizon_style_rewards`), each on batches of
whole steps with the same bits as per-step forwards (nothing during the rollout reads them);
then `_record_rewards` (rewards combined by `teamhoi.rl.reward_transforms.RewardTransform`,
the one place the PPO reward is made), `_chunks` and `_collection_metrics`.

Rewards (spec 5, 6): the style reward is the spec-6 blend of D_full on the full AMP window
and D_masked on the arm-masked window, computed with the discriminator snapshot the
sampler was last given (its version is stamped on every chunk). The mover body has no AMP
features: its style reward is 0 and its chunks carry `amp_windows=None`, and the config
sets the combined reward to the task reward (ppo.task_reward_weight=1, style weight 0).

Determinism: env seeds are derived from (config seed, actor index, group index), and the
action noise comes from the sampler's own `torch.Generator` (drawn by its noise model);
nothing reads global RNGs.
`state_dict()` captures environments mid-episode (as plain data, MuJoCo data included:
teamhoi.rl.plain_state, so checkpoints load with weights_only=True), the pending
observations, the generator and the metric accumulators, so a restored sampler continues
bit-exactly.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from teamhoi.config import TrainConfig
from teamhoi.constants import goal_multiplier
from teamhoi.nn.actor_critic import ActorCritic, pack_observations
from teamhoi.nn.discriminator import build_discriminators
from teamhoi.nn.network_config import NetworkConfig
from teamhoi.rl import plain_state
from teamhoi.rl.batch import RolloutChunk
from teamhoi.rl.exploration import ExplorationNoise, exploration_noise
from teamhoi.rl.reward_transforms import RewardTransform
from teamhoi.rl.team_size_draw import TeamSizeRedraw
from teamhoi.rl.wire import OBJECT_STATE_COLUMNS, object_state_columns
from teamhoi.task.env import CarryEnv

log = logging.getLogger(__name__)

# Agent rows per batch of the critic's and the discriminators' passes over a horizon
# (`Sampler._horizon_pieces`). Measured on the fine-tune network (one core): per agent the
# critic costs 0.67-0.75 of a 64-row forward from 256 to 1,024 rows per batch and more again
# at 2,048 (its activations, 4 tokens x 512 floats per row in the feed-forward, leave the
# caches); 512 rows keep a batch's activations near 4 MB.
HORIZON_ROWS = 512


@dataclass(frozen=True)
class GroupSpec:
    team_size: int
    table: str
    num_envs: int


def group_specs(cfg: TrainConfig, team_sizes: list[int] | None = None, num_envs: int | None = None) -> list[GroupSpec]:
    """The (team size, table) groups of a config, team size major: the config's layout
    (`EnvGroupsConfig.group_envs`) for its own groups, `num_envs` each when given."""
    sizes = cfg.envs.team_sizes if team_sizes is None else team_sizes
    layout = {(n, t): e for n, t, e in cfg.envs.group_envs()}
    return [
        GroupSpec(n, t, num_envs if num_envs is not None else layout.get((n, t), cfg.envs.envs_for_team_size(n)))
        for n in sizes
        for t in cfg.envs.tables
    ]


def env_seed(base_seed: int, actor_index: int, group_index: int) -> int:
    """Distinct, reproducible seed per (run seed, actor, group)."""
    return int((base_seed * 1_000_003 + actor_index * 10_007 + group_index * 101 + 17) % (2**31 - 1))


def carry_envs(
    cfg: TrainConfig, groups: list[GroupSpec], base_seed: int, actor_index: int = 0, episode_length: int | None = None
) -> list[CarryEnv]:
    """One CarryEnv of the run's environment settings per group, seeded by (run seed, actor,
    group index) (`env_seed`); `episode_length` replaces the config's."""
    ep_len = cfg.envs.episode_length if episode_length is None else episode_length
    amp_clip = cfg.amp.agent_frame_clip if cfg.amp.enabled else None
    return [
        CarryEnv(
            cfg.envs.env_config(
                g.team_size,
                g.table,
                g.num_envs,
                env_seed(base_seed, actor_index, i),
                episode_length=ep_len,
                amp_frame_clip=amp_clip,
                grace_table_height=cfg.shaping.grace_table_height,
                goal_distance_range=cfg.shaping.goal_distance_range,
            )
        )
        for i, g in enumerate(groups)
    ]


@dataclass
class SampleResult:
    """What one `Sampler.collect()` returns."""

    chunks: list[RolloutChunk]
    metrics: dict[str, float]  # reward-term means, episode statistics, timing (for logging)
    agent_steps: int
    episodes: list[Any] = field(default_factory=list)  # EpisodeMetrics of finished episodes
    # End-of-episode team-mean r_form of the episodes that ended, per (team_size, table)
    # (the judge of `select_best_window`, teamhoi.train.selection).
    final_r_form: dict[tuple[int, str], list[float]] = field(default_factory=dict)


@dataclass
class _Accumulator:
    """What one `collect()` sums over its steps for the metrics."""

    term_sums: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    term_count: int = 0
    episodes: list[Any] = field(default_factory=list)
    final_form: dict[tuple[int, str], list[float]] = field(default_factory=lambda: defaultdict(list))
    t_sim: float = 0.0  # physics + task
    t_net: float = 0.0  # networks


class Sampler:
    """Steps env groups with batched policy inference; see the module docstring.

    Parameters
    ----------
    cfg: the run config (envs, network, ppo reward weights, amp).
    actor_index: distinguishes the env seeds of several samplers of one run (Ray actors).
    team_sizes / num_envs: override the config's groups (evaluation at other team sizes).
    """

    def __init__(
        self,
        cfg: TrainConfig,
        actor_index: int = 0,
        team_sizes: list[int] | None = None,
        num_envs: int | None = None,
        episode_length: int | None = None,
        seed: int | None = None,
    ):
        self.cfg = cfg
        self.actor_index = actor_index
        base_seed = cfg.seed if seed is None else seed
        self.groups = group_specs(cfg, team_sizes, num_envs)
        self.envs = carry_envs(cfg, self.groups, base_seed, actor_index, episode_length)
        if cfg.envs.reward_weights:  # each CarryEnv applies them (EnvConfig.reward_weights)
            log.info("task reward weights overridden by envs.reward_weights: %s", self.envs[0].weights)
        self.obs_dims = self.envs[0].obs_dims
        self.action_dim = int(self.envs[0].action_dim)
        self.use_amp = cfg.uses_amp()
        self.max_team = max(g.team_size for g in self.groups)
        if cfg.network.max_team_size < self.max_team:
            raise ValueError(
                f"network.max_team_size={cfg.network.max_team_size} is smaller than the largest "
                f"team of this sampler ({self.max_team}); raise network.max_team_size"
            )
        self.pad_teammates = self.max_team - 1
        self.generator = torch.Generator().manual_seed(env_seed(base_seed, actor_index, 999_983))
        self.exploration: ExplorationNoise = exploration_noise(cfg.shaping)
        self.reward_transform = RewardTransform.from_config(cfg.ppo)
        self.policy = build_inference_policy(cfg, self.obs_dims, self.action_dim)
        self.discriminators = build_inference_discriminators(cfg) if self.use_amp else None
        self.policy_version = 0
        self.discriminator_version = 0
        self._pending = [env.reset() for env in self.envs]  # EnvStep whose obs are the next inputs
        # envs.team_size_draw='per_reset' (spec 3, teamhoi.rl.team_size_draw): the run's own
        # groups only (an evaluation sampler's team sizes / environments are fixed)
        self.redraw = None
        if cfg.envs.team_size_draw == "per_reset" and team_sizes is None and num_envs is None:
            self.redraw = TeamSizeRedraw(
                [(g.team_size, g.table) for g in self.groups],
                [g.num_envs for g in self.groups],
                env_seed(base_seed, actor_index, 999_979),
            )
        if cfg.envs.stagger_episodes:
            for i, env in enumerate(self.envs):
                stagger_first_episode(env, np.random.default_rng([env_seed(base_seed, actor_index, i), 7]))

    # ------------------------------------------------------------------ weights
    def set_policy(self, state_dict: dict[str, torch.Tensor], version: int) -> None:
        """Load the learner's exported inference weights (actor, critic, normalisers)."""
        self.policy.load_inference_state_dict(state_dict)
        self.policy_version = int(version)

    def set_discriminators(self, state_dict: dict[str, torch.Tensor] | None, version: int) -> None:
        if self.discriminators is not None and state_dict is not None:
            self.discriminators.load_state_dict(state_dict)
        self.discriminator_version = int(version)

    # ------------------------------------------------------------------ batching helpers
    def _flat_obs(self):
        """The pending observations of every group as ONE agent batch (teammates padded with
        a mask to the largest team; the model pads further in 'zero' mode) + each group's
        (start, stop) rows."""

        inp = pack_observations([s.obs for s in self._pending], pad_to=self.pad_teammates)
        spans, start = [], 0
        for g in self.groups:
            spans.append((start, start + g.num_envs * g.team_size))
            start = spans[-1][1]
        return inp, spans

    @torch.no_grad()
    def _infer(self, deterministic: bool):
        """The actor's actions and log-probs for the pending observations (the critic runs
        once per horizon: `_horizon_values`)."""
        inp, spans = self._flat_obs()
        noise = (
            None
            if deterministic
            else self.exploration.sample(
                inp, [(g.num_envs, g.team_size) for g in self.groups], self.action_dim, self.generator
            )
        )
        out = self.policy.act(
            inp,
            generator=self.generator,
            deterministic=deterministic,
            noise=noise,
            values=False,
        )
        return out.actions.numpy(), out.log_probs.numpy(), spans

    @property
    def _rows_per_step(self) -> int:
        """Agent rows of one control step over every group (the groups' current layout)."""
        return sum(g.num_envs * g.team_size for g in self.groups)

    def _horizon_pieces(self, steps: list[int]) -> list[list[int]]:
        """`steps` cut into runs of whole steps of at most `HORIZON_ROWS` agent rows (one step
        at least): the batches of the critic's and the discriminators' horizon passes.

        Only with one intra-op thread (a rollout actor's: one CPU each): there a GEMM's row
        does not depend on the rows batched with it, with several threads the kernels split
        the rows between the threads by the batch's size, so a row's rounding would change
        with the batch; one step per batch keeps the per-step bits there."""
        rows = self._rows_per_step
        per_step = max(1, HORIZON_ROWS // rows) if torch.get_num_threads() == 1 else 1
        return [steps[i : i + per_step] for i in range(0, len(steps), per_step)]

    def _split_rows(self, rows: np.ndarray, steps: list[int], out: list[list]) -> None:
        """Append each (step, group)'s (E, n) block of `rows` (step major, then group, each
        group in C order, as batched) to out[group]."""
        start = 0
        for _t in steps:
            for gi, g in enumerate(self.groups):
                stop = start + g.num_envs * g.team_size
                out[gi].append(rows[start:stop].reshape(g.num_envs, g.team_size))
                start = stop

    @torch.no_grad()
    def _horizon_values(self, buf) -> list[np.ndarray]:
        """The critic over the whole horizon, after the last step: each group's V(s_t) of
        every recorded step into buf's "values" (de-normalised; zeros with ppo.values_from
        'learner', whose learner evaluates them), and the returned V(pending observation)
        per group, (E, n): the bootstrap values.

        Nothing during the rollout reads V(s_t), so the critic runs here, on batches of
        whole steps (`_horizon_pieces`), instead of once per step on one step's rows: fewer,
        fuller GEMMs (docs/results/README.md "bench env --sampling"). The values are the
        same bits as per-step forwards (`ActorCritic.values_by_block`, one block per step;
        tests/unit/test_horizon_passes.py)."""
        T = len(buf[0]["actions"])
        obs_parts = ("proprio", "object", "goal", "teammates")

        def step_obs(t: int, gi: int):
            if t == T:  # the pending observations
                return self._pending[gi].obs
            return {k: buf[gi]["obs_" + k][t] for k in obs_parts}

        sampler_valued = self.cfg.ppo.values_from == "sampler"
        steps = list(range(T)) + [T] if sampler_valued else [T]
        rows = self._rows_per_step
        values: list[list[np.ndarray]] = [[] for _ in self.groups]
        for piece in self._horizon_pieces(steps):
            inp = pack_observations(
                [step_obs(t, gi) for t in piece for gi in range(len(self.groups))], pad_to=self.pad_teammates
            )
            self._split_rows(self.policy.values_by_block(inp, rows).numpy(), piece, values)
        for gi, g in enumerate(self.groups):
            buf[gi]["values"] = (
                values[gi][:T] if sampler_valued else [np.zeros((g.num_envs, g.team_size), np.float32)] * T
            )
        return [v[-1] for v in values]

    @torch.no_grad()
    def _truncation_values(self, steps) -> list[np.ndarray | None]:
        """Per group: (E, n) de-normalised V(last observation) of the environments this step
        truncated by the time limit (zeros for the others), or None when none did; one
        critic forward over every group's truncated agents (ppo.bootstrap_truncated)."""

        picks = []
        for step in steps:
            trunc = np.asarray(step.truncated, bool)
            if trunc.any() and step.final_obs is None:
                raise RuntimeError("ppo.bootstrap_truncated needs EnvStep.final_obs on truncation (auto-reset envs)")
            picks.append(np.flatnonzero(trunc))
        if not any(len(p) for p in picks):
            return [None] * len(steps)
        groups = [
            {k: getattr(s.final_obs, k)[p] for k in ("proprio", "object", "goal", "teammates")}
            for s, p in zip(steps, picks)
            if len(p)
        ]
        values = self.policy.value(pack_observations(groups, pad_to=self.pad_teammates)).numpy()
        out: list[np.ndarray | None] = []
        start = 0
        for g, p in zip(self.groups, picks):
            if not len(p):
                out.append(None)
                continue
            v = np.zeros((g.num_envs, g.team_size), np.float32)
            v[p] = values[start : start + len(p) * g.team_size].reshape(len(p), g.team_size)
            start += len(p) * g.team_size
            out.append(v)
        return out

    @torch.no_grad()
    def _horizon_style_rewards(self, buf) -> list[list[np.ndarray]]:
        """Spec 6 blended style reward of every recorded step, per group a list over the
        steps of (E, n), from the post-step AMP windows. As the critic's (`_horizon_values`):
        the discriminators run after the last step, on batches of whole steps, the same bits
        as per step (`DiscriminatorPair.style_rewards_by_block`, one block per step)."""
        T = len(buf[0]["task_rewards"])
        if not self.use_amp:
            return [[np.zeros((g.num_envs, g.team_size), np.float32)] * T for g in self.groups]
        groups = range(len(self.groups))
        rows = self._rows_per_step
        out: list[list[np.ndarray]] = [[] for _ in self.groups]
        for piece in self._horizon_pieces(list(range(T))):
            windows = np.concatenate([buf[gi]["amp_windows"][t].reshape(-1, 625) for t in piece for gi in groups])
            dist = [buf[gi]["np_dist_windows"][t] for t in piece for gi in groups]
            np_dist = np.concatenate([d.reshape(-1, d.shape[-1]) for d in dist])
            r = self.discriminators.style_rewards_by_block(torch.from_numpy(windows), torch.from_numpy(np_dist), rows)
            self._split_rows(r.numpy().astype(np.float32), piece, out)
        return out

    # ------------------------------------------------------------------ rollout
    def collect(self, horizon: int | None = None, deterministic: bool = False) -> SampleResult:
        """Step every group `horizon` times; return one chunk per group plus metrics."""
        T = self.cfg.ppo.horizon if horizon is None else horizon
        buf: list[dict[str, list]] = [defaultdict(list) for _ in self.groups]
        acc = _Accumulator()
        truncation: list[list[np.ndarray | None]] = []  # per step, per group (`_truncation_values`)
        for _t in range(T):
            t0 = time.perf_counter()
            actions, logp, spans = self._infer(deterministic)
            acc.t_net += time.perf_counter() - t0
            steps = self._act(buf, actions, logp, spans, acc)
            t0 = time.perf_counter()
            truncation.append(
                self._truncation_values(steps) if self.reward_transform.bootstrap_truncated else [None] * len(steps)
            )
            acc.t_net += time.perf_counter() - t0
            for gi, (g, step) in enumerate(zip(self.groups, steps)):
                self._record_outcome(buf[gi], g, step, acc)
                if self.redraw is not None:
                    self.redraw.observe(gi, step.done)
            self._pending = steps
        t0 = time.perf_counter()
        bootstrap = self._horizon_values(buf)
        self._record_rewards(buf, self._horizon_style_rewards(buf), truncation, acc)
        acc.t_net += time.perf_counter() - t0
        chunks = self._chunks(buf, bootstrap)
        metrics = self._collection_metrics(acc)
        if self.redraw is not None:
            metrics.update(self._regroup())
        return SampleResult(
            chunks=chunks,
            metrics=metrics,
            agent_steps=acc.term_count,
            episodes=acc.episodes,
            final_r_form=dict(acc.final_form),
        )

    def _regroup(self) -> dict[str, float]:
        """envs.team_size_draw='per_reset': move the environments that drew another team size
        this iteration to that size's group (teamhoi.rl.team_size_draw), after the chunks
        (whose bootstrap values are of the states before the move). Metrics: environments
        moved, and per team size the environments of the next iteration."""
        for gi, (keep, add) in enumerate(self.redraw.plan()):
            g = self.groups[gi]
            if add == 0 and len(keep) == g.num_envs:
                continue
            self._pending[gi] = self.envs[gi].regroup(keep, add)
            self.groups[gi] = GroupSpec(g.team_size, g.table, len(keep) + add)
        out = {"team_size_draw/moved": float(self.redraw.moved)}
        for n in sorted({g.team_size for g in self.groups}):
            out[f"team_size_draw/envs_n{n}"] = float(sum(g.num_envs for g in self.groups if g.team_size == n))
        return out

    def _act(self, buf, actions, logp, spans, acc: _Accumulator) -> list:
        """Record each group's inputs and sampled outputs, step its environments with the
        actions clipped to [-1, 1]; the groups' EnvSteps."""
        steps = []
        for gi, (g, env, (a, b)) in enumerate(zip(self.groups, self.envs, spans)):
            E, n = g.num_envs, g.team_size
            o = self._pending[gi].obs
            act = actions[a:b].reshape(E, n, -1)
            rec = buf[gi]
            rec["obs_proprio"].append(o.proprio)
            rec["obs_object"].append(o.object)
            rec["obs_goal"].append(o.goal)
            rec["obs_teammates"].append(o.teammates)
            if o.object_state is not None:  # what the wire carries instead (teamhoi.rl.wire)
                for name, value in object_state_columns(o).items():
                    rec[name].append(value)
            rec["actions"].append(act)
            rec["log_probs"].append(logp[a:b].reshape(E, n))
            t0 = time.perf_counter()
            steps.append(env.step(np.clip(act, -1.0, 1.0).astype(np.float32)))
            acc.t_sim += time.perf_counter() - t0
        return steps

    def _record_outcome(self, rec, g: GroupSpec, step, acc: _Accumulator) -> None:
        """One group's task rewards, dones, AMP windows, and its share of the metrics (the
        style rewards and the combined reward follow after the last step: `_record_rewards`)."""
        task = np.asarray(step.task_reward, np.float32)
        rec["task_rewards"].append(task)
        done = np.asarray(step.terminated) | np.asarray(step.truncated)
        rec["dones"].append(done)
        if self.use_amp:
            rec["amp_windows"].append(step.amp_window.reshape(g.num_envs, g.team_size, 625))
            rec["np_dist_windows"].append(step.np_dist_window)
        terms = step.rewards
        for name in terms.computed:
            acc.term_sums[name] += float(np.asarray(getattr(terms, name), np.float64).sum())
        acc.term_sums["task"] += float(task.sum())
        acc.term_count += g.num_envs * g.team_size
        if done.any():
            acc.final_form[(g.team_size, g.table)] += np.asarray(terms.r_form)[done].mean(axis=1).tolist()
        acc.episodes += list(step.episode_metrics)

    def _record_rewards(
        self, buf, styles: list[list[np.ndarray]], truncation: list[list[np.ndarray | None]], acc: _Accumulator
    ) -> None:
        """Each step's style rewards and combined PPO reward (`reward_transform`) per group,
        and the style reward's share of the metrics, step by step as the steps ran."""
        for t, truncated in enumerate(truncation):
            for gi, rec in enumerate(buf):
                style = styles[gi][t]
                rec["style_rewards"].append(style)
                rec["rewards"].append(self.reward_transform.combined(rec["task_rewards"][t], style, truncated[gi]))
                acc.term_sums["style"] += float(style.sum())

    def _chunks(self, buf, bootstrap: list[np.ndarray]) -> list[RolloutChunk]:
        """One RolloutChunk per group from the recorded steps, with V(next observation)
        (`bootstrap`, per group) as the bootstrap values."""
        chunks = []
        for gi, g in enumerate(self.groups):
            rec = buf[gi]
            stack = {k: np.stack(v, axis=0) for k, v in rec.items()}
            chunks.append(
                RolloutChunk(
                    team_size=g.team_size,
                    table=g.table,
                    policy_version=self.policy_version,
                    discriminator_version=self.discriminator_version,
                    obs_proprio=stack["obs_proprio"].astype(np.float32, copy=False),
                    obs_object=stack["obs_object"].astype(np.float32, copy=False),
                    obs_goal=stack["obs_goal"].astype(np.float32, copy=False),
                    obs_teammates=stack["obs_teammates"].astype(np.float32, copy=False),
                    actions=stack["actions"].astype(np.float32, copy=False),
                    log_probs=stack["log_probs"].astype(np.float32, copy=False),
                    values=stack["values"].astype(np.float32, copy=False),
                    task_rewards=stack["task_rewards"],
                    style_rewards=stack["style_rewards"],
                    rewards=stack["rewards"],
                    dones=stack["dones"].astype(bool),
                    bootstrap_values=bootstrap[gi].astype(np.float32),
                    amp_windows=stack["amp_windows"].astype(np.float32, copy=False) if self.use_amp else None,
                    np_dist_windows=stack["np_dist_windows"].astype(np.float32, copy=False) if self.use_amp else None,
                    # (every step's, or none: a sampler resumed from a checkpoint written before
                    # AgentObs had the state sends its first chunk with the full columns)
                    **{
                        name: stack[name]
                        for name in OBJECT_STATE_COLUMNS
                        if len(rec.get(name, ())) == len(rec["actions"])
                    },
                )
            )
        return chunks

    def _collection_metrics(self, acc: _Accumulator) -> dict[str, float]:
        """Reward-term means per agent step, timing, episode statistics, end-of-episode r_form."""
        metrics = {f"reward/{k}": v / max(acc.term_count, 1) for k, v in acc.term_sums.items()}
        metrics["time/sim_s"] = acc.t_sim
        metrics["time/inference_s"] = acc.t_net
        metrics["reward/combined"] = self.reward_transform.combined_mean(
            metrics.get("reward/task", 0.0), metrics.get("reward/style", 0.0)
        )
        metrics.update(episode_statistics(acc.episodes))
        final_form = acc.final_form
        for n in sorted({n for n, _ in final_form}):
            metrics[f"final_r_form/n{n}"] = float(np.mean([x for (m, _), v in final_form.items() if m == n for x in v]))
        return metrics

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """Everything the sampler's future depends on (for bit-exact resume)."""

        state = {
            "envs": plain_state.capture(self.envs),
            "pending": plain_state.capture(self._pending),
            "generator": self.generator.get_state(),
            "policy_version": self.policy_version,
            "discriminator_version": self.discriminator_version,
        }
        if self.redraw is not None:  # the groups' sizes now, the draws' generator and marks
            state["team_size_draw"] = self.redraw.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore onto this sampler's freshly built environments (same configuration)."""

        if isinstance(state["envs"], (bytes, bytearray)):
            raise ValueError(
                "sampler.envs: this checkpoint stores the environments pickled (written before "
                "checkpoints became plain data); resuming would unpickle them, which is refused. "
                "Continue from its weights with --init-from RUN (a new run folder) instead"
            )
        if self.redraw is not None:
            draw = state.get("team_size_draw")
            if draw is None:
                raise ValueError(
                    "sampler: this checkpoint was written with envs.team_size_draw='fixed', the config "
                    "says 'per_reset'; resume with the checkpoint's setting"
                )
            # the fresh environments take the checkpoint's group sizes first, so that every
            # saved MjData has its counterpart to be restored onto
            for gi, e in enumerate(draw["num_envs"]):
                g = self.groups[gi]
                if e != g.num_envs:
                    self.envs[gi].regroup(np.arange(min(e, g.num_envs)), max(0, e - g.num_envs))
                    self.groups[gi] = GroupSpec(g.team_size, g.table, int(e))
            self.redraw.load_state_dict(draw)
        elif "team_size_draw" in state:
            raise ValueError(
                "sampler: this checkpoint was written with envs.team_size_draw='per_reset', the config "
                "says 'fixed'; resume with the checkpoint's setting"
            )
        self.envs = plain_state.restore(state["envs"], self.envs)
        self._pending = plain_state.restore(state["pending"], self._pending)
        self.generator.set_state(state["generator"])
        self.policy_version = int(state["policy_version"])
        self.discriminator_version = int(state["discriminator_version"])


def stagger_first_episode(env, rng: np.random.Generator) -> None:
    """Advance each environment's step counter to a random point of its first episode
    (uniform in [0, episode_length)), so the first episodes end at different times and
    later resets stay spread out. Only the time-limit changes: the state is a fresh reset.
    The first episodes are therefore shorter in the episode statistics."""
    offsets = rng.integers(0, env.episode_length, size=env.num_envs)
    env.step_count[:] = offsets


def episode_statistics(episodes: list[Any]) -> dict[str, float]:
    """Per-team-size mean return, length and success of finished episodes (spec 10)."""
    by_n: dict[int, list] = defaultdict(list)
    for ep in episodes:
        by_n[int(ep.team_size)].append(ep)
    out: dict[str, float] = {}
    succ_all = []
    for n, eps in sorted(by_n.items()):
        out[f"return/n{n}"] = float(np.mean([e.return_mean for e in eps]))
        out[f"episode_length/n{n}"] = float(np.mean([e.length for e in eps]))
        s = [float(bool(e.success)) for e in eps]
        out[f"success/n{n}"] = float(np.mean(s))
        succ_all += s
        out[f"episodes/n{n}"] = float(len(eps))
        out[f"fall_rate/n{n}"] = float(np.mean([float(e.fell) for e in eps]))
    if succ_all:
        out["success_rate"] = float(np.mean(succ_all))
    return out


# ---------------------------------------------------------------------- model builders


def network_config(cfg: TrainConfig, proprio_dim: int, action_dim: int):
    """The run's `NetworkConfig` (teamhoi.nn.network_config): its `network` section with the
    values the run derives beside it, the body's dimensions, the stage's goal multiplier
    (spec 4.3 / 9), PPO's observation / value normalisation switches and the mirror symmetry
    (`shaping.mirror_symmetry`, not in the spec)."""

    return NetworkConfig.from_config(
        cfg.network,
        proprio_dim=int(proprio_dim),
        action_dim=int(action_dim),
        goal_multiplier=goal_multiplier(cfg.envs.stage),
        value_norm=cfg.ppo.value_normalization,
        value_norm_clip=cfg.ppo.value_norm_clip,
        obs_normalization=cfg.ppo.obs_normalization,
        mirror_symmetry=cfg.shaping.mirror_symmetry,
    )


def build_actor_critic(cfg: TrainConfig, proprio_dim: int, action_dim: int):

    return ActorCritic(network_config(cfg, proprio_dim, action_dim))


def build_inference_policy(cfg: TrainConfig, obs_dims, action_dim: int):
    """The sampler's inference copy (actor + critic + normalisers); weights come from the
    learner via `Sampler.set_policy`."""
    model = build_actor_critic(cfg, obs_dims.proprio, action_dim)
    model.eval()
    return model


def build_inference_discriminators(cfg: TrainConfig):

    model = build_discriminators(cfg.amp)
    model.eval()
    return model
