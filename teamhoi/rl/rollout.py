"""The sampler: env groups + an inference copy of the policy + a discriminator snapshot ->
one `RolloutChunk` per env group per iteration (ARCHITECTURE "data flow"; INTERFACES
"rl/rollout.py").

Used unchanged by the single-process trainer (`teamhoi.train.single_process`) and by the
Ray rollout actor (services/actor), which only moves weights in and chunks out: no Ray,
sockets or files here.

Environment groups: one `CarryEnv` per (team size, table) of the config, each with
`envs.envs_per_group` environments. Every control step all agents of all groups are
evaluated in ONE batched forward pass (teammate tokens padded to the largest team in the
batch with a key-padding mask, or zero-padded to `network.max_team_size` in "zero" mode,
spec 7), then actions are split back and each group is stepped.

Rewards (spec 5, 6): combined r = w_task r_task + w_style r_style with the config's
weights (0.5 / 0.5). The style reward is the spec-6 blend of D_full on the full AMP window
and D_masked on the arm-masked window, computed with the discriminator snapshot the
sampler was last given (its version is stamped on every chunk). The mover body has no AMP
features: its style reward is 0 and its chunks carry `amp_windows=None`, and the config
sets the combined reward to the task reward (ppo.task_reward_weight=1, style weight 0).

Determinism: env seeds are derived from (config seed, actor index, group index), and the
action noise comes from the sampler's own `torch.Generator`; nothing reads global RNGs.
`state_dict()` captures environments mid-episode (as plain data, MuJoCo data included:
teamhoi.rl.plain_state, so checkpoints load with weights_only=True), the pending
observations, the generator and the metric accumulators, so a restored sampler continues
bit-exactly.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from teamhoi.config import TrainConfig
from teamhoi.rl.batch import RolloutChunk
from teamhoi.task.rewards import spread_potential

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GroupSpec:
    team_size: int
    table: str
    num_envs: int


def group_specs(cfg: TrainConfig, team_sizes: list[int] | None = None,
                num_envs: int | None = None) -> list[GroupSpec]:
    """The (team size, table) groups of a config, team size major."""
    from teamhoi.config import envs_for_team_size

    sizes = cfg.envs.team_sizes if team_sizes is None else team_sizes
    return [GroupSpec(n, t, envs_for_team_size(cfg.envs, n) if num_envs is None else num_envs)
            for n in sizes for t in cfg.envs.tables]


def env_seed(base_seed: int, actor_index: int, group_index: int) -> int:
    """Distinct, reproducible seed per (run seed, actor, group)."""
    return int((base_seed * 1_000_003 + actor_index * 10_007 + group_index * 101 + 17) % (2**31 - 1))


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


class Sampler:
    """Steps env groups with batched policy inference; see the module docstring.

    Parameters
    ----------
    cfg: the run config (envs, network, ppo reward weights, amp).
    actor_index: distinguishes the env seeds of several samplers of one run (Ray actors).
    team_sizes / num_envs: override the config's groups (evaluation at other team sizes).
    """

    def __init__(self, cfg: TrainConfig, actor_index: int = 0, team_sizes: list[int] | None = None,
                 num_envs: int | None = None, episode_length: int | None = None, seed: int | None = None,
                 spawn_radius: tuple[float, float] | None = None):
        from teamhoi.task.env import CarryEnv, EnvConfig

        self.cfg = cfg
        self.actor_index = actor_index
        base_seed = cfg.seed if seed is None else seed
        self.groups = group_specs(cfg, team_sizes, num_envs)
        ep_len = cfg.envs.episode_length if episode_length is None else episode_length
        spawn = tuple(cfg.envs.spawn_radius) if spawn_radius is None else tuple(spawn_radius)
        self.envs = [
            CarryEnv(EnvConfig(team_size=g.team_size, table=g.table, stage=cfg.envs.stage, num_envs=g.num_envs,
                               body=cfg.envs.body, seed=env_seed(base_seed, actor_index, i), episode_length=ep_len,
                               task_variant=cfg.envs.task_variant, table_leg_friction=cfg.envs.table_leg_friction,
                               table_mass_scale=cfg.envs.table_mass_scale, spawn_radius=spawn,
                               fall_grace_steps=cfg.envs.fall_grace_steps,
                               grace_table_height=cfg.envs.grace_table_height,
                               amp_frame_clip=cfg.amp.agent_frame_clip if cfg.amp.enabled else None))
            for i, g in enumerate(self.groups)
        ]
        if cfg.envs.reward_weights is not None:
            from teamhoi.task.rewards import RewardWeights

            weights = RewardWeights(*cfg.envs.reward_weights)
            log.info("task reward weights overridden by envs.reward_weights: %s", weights)
            for env in self.envs:
                env.weights = weights  # CarryEnv.weights: the weights compute_rewards uses each step
        if cfg.envs.still_weight:
            for env in self.envs:
                env.weights = dataclasses.replace(env.weights, still=float(cfg.envs.still_weight))
            log.info("r_still (not in spec 5) added to the task reward with weight %g (envs.still_weight)",
                     cfg.envs.still_weight)
        self.obs_dims = self.envs[0].obs_dims
        self.action_dim = int(self.envs[0].action_dim)
        self.use_amp = bool(cfg.amp.enabled) and cfg.envs.body == "humanoid"
        self.max_team = max(g.team_size for g in self.groups)
        if cfg.network.max_team_size < self.max_team:
            raise ValueError(f"network.max_team_size={cfg.network.max_team_size} is smaller than the largest "
                             f"team of this sampler ({self.max_team}); raise network.max_team_size")
        self.pad_teammates = self.max_team - 1
        self.generator = torch.Generator().manual_seed(env_seed(base_seed, actor_index, 999_983))
        self.policy = build_inference_policy(cfg, self.obs_dims, self.action_dim)
        self.discriminators = build_inference_discriminators(cfg) if self.use_amp else None
        self.policy_version = 0
        self.discriminator_version = 0
        self._pending = [env.reset() for env in self.envs]  # EnvStep whose obs are the next inputs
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
        from teamhoi.nn.actor_critic import pack_observations

        inp = pack_observations([s.obs for s in self._pending], pad_to=self.pad_teammates)
        spans, start = [], 0
        for g in self.groups:
            spans.append((start, start + g.num_envs * g.team_size))
            start = spans[-1][1]
        return inp, spans

    @torch.no_grad()
    def _infer(self, deterministic: bool):
        inp, spans = self._flat_obs()
        rho = self.cfg.ppo.team_noise_correlation
        noise = None
        if rho > 0.0 and not deterministic:
            # the object token's first two values: the table centre relative to the agent, heading frame (spec 4)
            inward = inp.object[:, :2] if self.cfg.ppo.team_noise_frame == "table" else None
            noise = team_correlated_noise([(g.num_envs, g.team_size) for g in self.groups], self.action_dim, rho,
                                          self.generator, inward=inward,
                                          team_sizes=self.cfg.ppo.team_noise_team_sizes)
        out = self.policy.act(inp, generator=self.generator, deterministic=deterministic, noise=noise)
        return out.actions.numpy(), out.log_probs.numpy(), out.values.numpy(), spans

    @torch.no_grad()
    def _values(self):
        inp, spans = self._flat_obs()
        return self.policy.value(inp).numpy(), spans

    @torch.no_grad()
    def _truncation_values(self, steps) -> list[np.ndarray | None]:
        """Per group: (E, n) de-normalised V(last observation) of the environments this step
        truncated by the time limit (zeros for the others), or None when none did; one
        critic forward over every group's truncated agents (ppo.bootstrap_truncated)."""
        from teamhoi.nn.actor_critic import pack_observations

        picks = []
        for step in steps:
            trunc = np.asarray(step.truncated, bool)
            if trunc.any() and step.final_obs is None:
                raise RuntimeError("ppo.bootstrap_truncated needs EnvStep.final_obs on truncation (auto-reset envs)")
            picks.append(np.flatnonzero(trunc))
        if not any(len(p) for p in picks):
            return [None] * len(steps)
        groups = [{k: getattr(s.final_obs, k)[p] for k in ("proprio", "object", "goal", "teammates")}
                  for s, p in zip(steps, picks) if len(p)]  # fmt: skip
        values = self.policy.value(pack_observations(groups, pad_to=self.pad_teammates)).numpy()
        out, start = [], 0
        for g, p in zip(self.groups, picks):
            if not len(p):
                out.append(None)
                continue
            v = np.zeros((g.num_envs, g.team_size), np.float32)
            v[p] = values[start:start + len(p) * g.team_size].reshape(len(p), g.team_size)
            start += len(p) * g.team_size
            out.append(v)
        return out

    @torch.no_grad()
    def _style_rewards(self, steps) -> list[np.ndarray]:
        """Spec 6 blended style reward per group, (E, n), from the post-step AMP windows."""
        if not self.use_amp:
            return [np.zeros((g.num_envs, g.team_size), np.float32) for g in self.groups]
        windows = np.concatenate([s.amp_window.reshape(-1, 625) for s in steps], axis=0)
        np_dist = np.concatenate([s.np_dist_window.reshape(-1, s.np_dist_window.shape[-1]) for s in steps], axis=0)
        r = self.discriminators.style_reward(torch.from_numpy(windows), torch.from_numpy(np_dist)).numpy()
        out, start = [], 0
        for g in self.groups:
            B = g.num_envs * g.team_size
            out.append(r[start:start + B].reshape(g.num_envs, g.team_size).astype(np.float32))
            start += B
        return out

    def _spread_shaping(self, steps) -> list[np.ndarray]:
        """Potential-based shaping k (gamma Phi(s') - Phi(s)) per group, (E, n) (ppo.spread_shaping).

        s is the state each action was taken in (the pending observations, the first ones after
        a reset), s' the post-step state before any auto-reset: the next observations, or for a
        time-limit truncation the final observations. After a fall (termination) Phi(s') = 0,
        the terminal-state convention under which shaping leaves the optimal policy unchanged.
        Phi depends only on the teammate tokens' angles (spec 4), so it is read off the raw
        observations and needs nothing from the simulator.
        """
        k, gamma = self.cfg.ppo.spread_shaping, self.cfg.ppo.gamma
        out = []
        for gi, step in enumerate(steps):
            phi_before = spread_potential(self._pending[gi].obs.teammates[..., 0])
            phi_after = spread_potential(step.obs.teammates[..., 0])
            truncated, terminated = np.asarray(step.truncated), np.asarray(step.terminated)
            if truncated.any():
                if step.final_obs is None:
                    raise RuntimeError("ppo.spread_shaping needs EnvStep.final_obs on truncation (auto-reset envs)")
                phi_after[truncated] = spread_potential(step.final_obs.teammates[truncated][..., 0])
            phi_after[terminated] = 0.0
            out.append((k * (gamma * phi_after - phi_before)).astype(np.float32))
        return out

    # ------------------------------------------------------------------ rollout
    def collect(self, horizon: int | None = None, deterministic: bool = False) -> SampleResult:
        """Step every group `horizon` times; return one chunk per group plus metrics."""
        T = self.cfg.ppo.horizon if horizon is None else horizon
        w_task, w_style = self.cfg.ppo.task_reward_weight, self.cfg.ppo.style_reward_weight
        G = len(self.groups)
        buf: list[dict[str, list]] = [defaultdict(list) for _ in range(G)]
        term_sums: dict[str, float] = defaultdict(float)
        term_count = 0
        episodes = []
        final_form: dict[tuple[int, str], list[float]] = defaultdict(list)
        t_sim = t_net = 0.0  # where the collection's time goes: physics + task, networks
        for _t in range(T):
            t0 = time.perf_counter()
            actions, logp, values, spans = self._infer(deterministic)
            t_net += time.perf_counter() - t0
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
                rec["actions"].append(act)
                rec["log_probs"].append(logp[a:b].reshape(E, n))
                rec["values"].append(values[a:b].reshape(E, n))
                t0 = time.perf_counter()
                step = env.step(np.clip(act, -1.0, 1.0).astype(np.float32))
                t_sim += time.perf_counter() - t0
                steps.append(step)
            shaping = self._spread_shaping(steps) if self.cfg.ppo.spread_shaping > 0 else None
            t0 = time.perf_counter()
            styles = self._style_rewards(steps)
            boot_final = self._truncation_values(steps) if self.cfg.ppo.bootstrap_truncated else None
            t_net += time.perf_counter() - t0
            for gi, (g, step) in enumerate(zip(self.groups, steps)):
                rec = buf[gi]
                task = np.asarray(step.task_reward, np.float32)
                style = styles[gi]
                rec["task_rewards"].append(task)
                rec["style_rewards"].append(style)
                reward = w_task * task + w_style * style
                if boot_final is not None and boot_final[gi] is not None:
                    reward = reward + self.cfg.ppo.gamma * boot_final[gi]  # zero except truncated envs
                if shaping is not None:
                    reward = reward + shaping[gi]
                    term_sums["spread_shaping"] += float(shaping[gi].sum())
                rec["rewards"].append(reward.astype(np.float32))
                done = np.asarray(step.terminated) | np.asarray(step.truncated)
                rec["dones"].append(done)
                if self.use_amp:
                    rec["amp_windows"].append(step.amp_window.reshape(g.num_envs, g.team_size, 625))
                    rec["np_dist_windows"].append(step.np_dist_window)
                terms = step.rewards
                for name in terms.computed:
                    term_sums[name] += float(np.asarray(getattr(terms, name), np.float64).sum())
                term_sums["task"] += float(task.sum())
                term_sums["style"] += float(style.sum())
                term_count_g = g.num_envs * g.team_size
                term_count += term_count_g
                if done.any():
                    final_form[(g.team_size, g.table)] += np.asarray(terms.r_form)[done].mean(axis=1).tolist()
                episodes += list(step.episode_metrics)
            self._pending = steps
        boot, spans = self._values()
        chunks = []
        for gi, g in enumerate(self.groups):
            rec = buf[gi]
            a, b = spans[gi]
            stack = {k: np.stack(v, axis=0) for k, v in rec.items()}
            chunks.append(RolloutChunk(
                team_size=g.team_size, table=g.table, policy_version=self.policy_version,
                discriminator_version=self.discriminator_version,
                obs_proprio=stack["obs_proprio"].astype(np.float32, copy=False),
                obs_object=stack["obs_object"].astype(np.float32, copy=False),
                obs_goal=stack["obs_goal"].astype(np.float32, copy=False),
                obs_teammates=stack["obs_teammates"].astype(np.float32, copy=False),
                actions=stack["actions"].astype(np.float32, copy=False),
                log_probs=stack["log_probs"].astype(np.float32, copy=False),
                values=stack["values"].astype(np.float32, copy=False),
                task_rewards=stack["task_rewards"], style_rewards=stack["style_rewards"],
                rewards=stack["rewards"], dones=stack["dones"].astype(bool),
                bootstrap_values=boot[a:b].reshape(g.num_envs, g.team_size).astype(np.float32),
                amp_windows=stack["amp_windows"].astype(np.float32, copy=False) if self.use_amp else None,
                np_dist_windows=stack["np_dist_windows"].astype(np.float32, copy=False) if self.use_amp else None,
            ))
        metrics = {f"reward/{k}": v / max(term_count, 1) for k, v in term_sums.items()}
        metrics["time/sim_s"] = t_sim
        metrics["time/inference_s"] = t_net
        metrics["reward/combined"] = w_task * metrics.get("reward/task", 0.0) + w_style * metrics.get("reward/style", 0.0)
        metrics.update(episode_statistics(episodes))
        for n in sorted({n for n, _ in final_form}):
            metrics[f"final_r_form/n{n}"] = float(np.mean([x for (m, _), v in final_form.items() if m == n for x in v]))
        return SampleResult(chunks=chunks, metrics=metrics, agent_steps=term_count, episodes=episodes,
                            final_r_form=dict(final_form))

    # ------------------------------------------------------------------ evaluation
    @torch.no_grad()
    def evaluate_episodes(self, deterministic: bool = True, max_steps: int | None = None) -> list[dict[str, Any]]:
        """Run every environment from a fresh reset until its first episode ends and report,
        per group, the reward terms of that final step (end-of-episode r_form etc.), plus
        the finished episodes' metrics. For evaluation samplers only: the envs are reset.

        Returns one dict per group: team_size, table, num_episodes, `final/<term>` means
        over environments (e.g. `final/r_form`), success, length.
        """
        self._pending = [env.reset() for env in self.envs]
        finals: list[dict[str, list]] = [defaultdict(list) for _ in self.groups]
        finished = [np.zeros(g.num_envs, bool) for g in self.groups]
        lengths = [np.zeros(g.num_envs, np.int64) for g in self.groups]
        episodes = [[] for _ in self.groups]
        limit = max_steps or 10**7
        t = 0
        while not all(f.all() for f in finished) and t < limit:
            actions, _, _, spans = self._infer(deterministic)
            steps = []
            for gi, (g, env, (a, b)) in enumerate(zip(self.groups, self.envs, spans)):
                act = actions[a:b].reshape(g.num_envs, g.team_size, -1)
                step = env.step(np.clip(act, -1.0, 1.0).astype(np.float32))
                steps.append(step)
                done = np.asarray(step.terminated) | np.asarray(step.truncated)
                lengths[gi][~finished[gi]] += 1
                new = done & ~finished[gi]
                if new.any():
                    for name in step.rewards.computed:
                        finals[gi][name] += np.asarray(getattr(step.rewards, name))[new].mean(axis=1).tolist()
                    first = {int(i) for i in np.nonzero(new)[0]}
                    episodes[gi] += [m for m in step.episode_metrics if int(m.env_index) in first]
                finished[gi] |= done
            self._pending = steps
            t += 1
        out = []
        for gi, g in enumerate(self.groups):
            rec = {"team_size": g.team_size, "table": g.table, "num_episodes": int(finished[gi].sum()),
                   "length": float(lengths[gi][finished[gi]].mean()) if finished[gi].any() else float("nan")}
            for name, vals in finals[gi].items():
                rec[f"final/{name}"] = float(np.mean(vals))
            if episodes[gi]:
                rec["success"] = float(np.mean([bool(m.success) for m in episodes[gi]]))
            out.append(rec)
        return out

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """Everything the sampler's future depends on (for bit-exact resume)."""
        from teamhoi.rl import plain_state

        return {
            "envs": plain_state.capture(self.envs),
            "pending": plain_state.capture(self._pending),
            "generator": self.generator.get_state(),
            "policy_version": self.policy_version,
            "discriminator_version": self.discriminator_version,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore onto this sampler's freshly built environments (same configuration)."""
        from teamhoi.rl import plain_state

        if isinstance(state["envs"], (bytes, bytearray)):
            raise ValueError("sampler.envs: this checkpoint stores the environments pickled (written before "
                             "checkpoints became plain data); resuming would unpickle them, which is refused. "
                             "Continue from its weights with --init-from RUN (a new run folder) instead")
        self.envs = plain_state.restore(state["envs"], self.envs)
        self._pending = plain_state.restore(state["pending"], self._pending)
        self.generator.set_state(state["generator"])
        self.policy_version = int(state["policy_version"])
        self.discriminator_version = int(state["discriminator_version"])


def team_correlated_noise(groups: list[tuple[int, int]], action_dim: int, rho: float,
                          generator: torch.Generator | None = None, inward: torch.Tensor | None = None,
                          team_sizes: list[int] | None = None) -> torch.Tensor:
    """Standard-normal exploration noise (B, A), correlated between the agents of one env.

    groups: (num_envs, team_size) per group, in the sampler's flat row order (env-major, then
    agent). eps = sqrt(rho) z_team + sqrt(1 - rho) z_agent with z_team drawn once per
    environment and action dimension: every element is still marginally N(0, 1), so the
    policy's Gaussian log-probs, the PPO ratio and the deterministic evaluation are unchanged;
    teammates' noises have correlation rho. Actions are in each agent's heading frame, so agents
    that face the table centre get the same "sideways" push and turn round it TOGETHER, the
    one move that climbs r_cov for an opposite pair (a lone agent's move costs r_ang; see
    docs/results/README.md). The likelihood-ratio gradient with marginal
    log-probs then also credits each agent with its teammates' correlated action effects
    (Stein's lemma: E[eps_i R] = sum_j Sigma_ij E[dR/da_j]), a bias toward team-coherent moves
    of the shared policy; rho = 0 is the plain estimator of spec 8.

    inward (B, 2), optional (the mover's "table" frame): each agent's vector to the table
    centre in its heading frame. The team component of action dims 0 and 1 (forward and
    leftward velocity) is then drawn as (radial, tangential) and rotated into each agent's
    heading frame by the unit inward vector c and its +90 degree turn t: (z_r c + z_t t). The
    same z_t moves every agent the same way round the table whether it faces the table, away
    from it or along the rim (the heading frame's "sideways" does that only when all face
    alike). (c, t) is orthonormal, so the marginal stays N(0, I).
    team_sizes: only environments of these team sizes get the team component (the others
    rho = 0); None = all.
    """
    if not 0.0 <= rho <= 1.0:
        raise ValueError(f"team_noise_correlation must be in [0, 1], got {rho}")
    total = sum(e * n for e, n in groups)
    if inward is not None:
        if action_dim < 2 or tuple(inward.shape) != (total, 2):
            raise ValueError(f"team_correlated_noise: inward must be ({total}, 2) with action_dim >= 2, "
                             f"got {tuple(inward.shape)} and {action_dim}")
    parts, row = [], 0
    for num_envs, team_size in groups:
        team = torch.randn((num_envs, 1, action_dim), generator=generator).expand(num_envs, team_size, action_dim)
        own = torch.randn((num_envs, team_size, action_dim), generator=generator)
        r = rho if team_sizes is None or team_size in team_sizes else 0.0
        if inward is not None:
            c = inward[row:row + num_envs * team_size].reshape(num_envs, team_size, 2).to(team.dtype)
            c = c / torch.linalg.vector_norm(c, dim=-1, keepdim=True).clamp_min(1e-6)
            t = torch.stack([-c[..., 1], c[..., 0]], dim=-1)
            planar = team[..., 0:1] * c + team[..., 1:2] * t
            team = torch.cat([planar, team[..., 2:]], dim=-1)
        parts.append((math.sqrt(r) * team + math.sqrt(1.0 - r) * own).reshape(num_envs * team_size, action_dim))
        row += num_envs * team_size
    return torch.cat(parts, dim=0)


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

def goal_multiplier(stage: str) -> float:
    """Spec 4.3 / 9: the goal token is scaled by 0 in stage 1 and 1 afterwards."""
    return 0.0 if stage == "stage1" else 1.0


def network_config(cfg: TrainConfig, proprio_dim: int, action_dim: int):
    """`teamhoi.nn.actor_critic.NetworkConfig` from the run config (same field names)."""
    from teamhoi.nn.actor_critic import NetworkConfig

    n = cfg.network
    return NetworkConfig(
        proprio_dim=int(proprio_dim), action_dim=int(action_dim), architecture=n.architecture,
        teammate_padding=n.teammate_padding, max_team_size=n.max_team_size, token_dim=n.token_dim,
        tokenizer_hidden=tuple(n.tokenizer_hidden), num_layers=n.num_layers, heads=n.heads, ffn_dim=n.ffn_dim,
        head_hidden=tuple(n.head_hidden), log_std=n.log_std, goal_multiplier=goal_multiplier(cfg.envs.stage),
        obs_norm_parts=tuple(n.obs_norm_parts) if cfg.ppo.obs_normalization else (),
        obs_norm_clip=n.obs_norm_clip, value_norm=cfg.ppo.value_normalization, value_norm_clip=cfg.ppo.value_norm_clip,
        tokenizer_final_relu=n.tokenizer_final_relu, init=n.init,
        mirror_symmetry="mover" if n.mirror_symmetry else "none",
    )


def build_actor_critic(cfg: TrainConfig, proprio_dim: int, action_dim: int):
    from teamhoi.nn.actor_critic import ActorCritic

    return ActorCritic(network_config(cfg, proprio_dim, action_dim))


def build_inference_policy(cfg: TrainConfig, obs_dims, action_dim: int):
    """The sampler's inference copy (actor + critic + normalisers); weights come from the
    learner via `Sampler.set_policy`."""
    model = build_actor_critic(cfg, obs_dims.proprio, action_dim)
    model.eval()
    return model


def build_inference_discriminators(cfg: TrainConfig):
    from teamhoi.nn.discriminator import build_discriminators

    model = build_discriminators(cfg.amp)
    model.eval()
    return model
