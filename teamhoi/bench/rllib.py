"""`teamhoi bench rllib`: this project's sampler against stock RLlib's MultiAgentEnvRunner on
the same task, agent-steps/s side by side (issue #27, "the RLlib anchor").

Both systems sample the same team sizes, table, body and stage, on the same number of CPU
workers (Ray actors, one CPU and one torch thread each), with the same number of
environments per worker and the same policy network with the same weights:

- ours: `teamhoi.rl.rollout.Sampler`, what the rollout actor (services/actor/worker.py)
  runs every iteration: one CarryEnv of E environments per team size, one batched forward
  of actor AND critic over all agents per control step (the values go into the chunks).
  AMP is off (`amp.enabled=false`): the RLlib wrapper has no style reward, so neither side
  evaluates discriminators.
- rllib: `ray.rllib.env.multi_agent_env_runner.MultiAgentEnvRunner` (new API stack) over
  E copies of `teamhoi.integrations.rllib_env.TeamHOIMultiAgentEnv` (its sync vector env),
  with RLlib's env-to-module / module-to-env connectors, episode bookkeeping and
  TorchDiagGaussian sampling. The RLModule (`--rllib-module`):
  * `teamhoi` (default): this project's ActorCritic wrapped as an RLModule
    (`teamhoi.integrations.rllib_module`), loaded with our sampler's weights, running
    actor and critic in the exploration forward (`values_at_sampling`): equal inference
    work per agent-step, so the ratio measures the samplers, not the networks;
  * `ppo-mlp`: RLlib's stock DefaultPPOTorchRLModule (256 x 256 MLP, actor only during
    sampling): what a user of stock RLlib gets, a much cheaper network.

Each worker process hosts one of each (built per team size, the RLlib runner exactly as
EnvRunnerGroup builds a remote one: `MultiAgentEnvRunner(config, worker_index=i)`), so
both run under the same process, thread and CPU settings. Runs alternate ours / rllib
`--repeats` times after a warm-up; each run is T control steps of every environment on
all workers at once (`Sampler.collect(T)` / `sample(num_timesteps=T*E)`), timed at the
driver, and the medians are reported. Only the number of agent-steps travels back: the
rollout data stay in the workers on both sides (the wire is `teamhoi bench pipeline`'s).

Last line: `rllib: ours X agent-steps/s, rllib Y, ratio X/Y` (X, Y: all team sizes'
agent-steps over the sum of their median run times).
"""

from __future__ import annotations

import argparse
import logging
import os
import time

from teamhoi.commands.argtypes import positive_int, team_sizes
from teamhoi.config import TrainConfig, load_config
from teamhoi.constants import BODY_KINDS

RLLIB_MODULES = ("teamhoi", "ppo-mlp")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--team-sizes", type=team_sizes, default=[2, 4, 8], help="comma-separated n (default 2,4,8)")
    parser.add_argument(
        "--num-workers",
        type=positive_int,
        default=2,
        help="CPU workers (Ray actors, one CPU each) per system (default 2)",
    )
    parser.add_argument("--num-envs", type=positive_int, default=8, help="environments per worker (default 8)")
    parser.add_argument("--steps", type=positive_int, default=24, help="control steps per timed run (default 24)")
    parser.add_argument("--repeats", type=positive_int, default=2, help="alternating ours/rllib runs; medians reported")
    parser.add_argument(
        "--preset",
        default="finetune",
        help="config preset of the network and stage (default finetune: paper network, 2..8 agents)",
    )
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)"
    )
    parser.add_argument("--table", default="round", help="table name (assets/tables), default round")
    parser.add_argument("--body", default="humanoid", choices=list(BODY_KINDS), help="agent body (default humanoid)")
    parser.add_argument(
        "--rllib-module",
        default="teamhoi",
        choices=RLLIB_MODULES,
        help="RLModule of the RLlib side (default teamhoi: this project's actor-critic)",
    )
    parser.add_argument("--seed", type=int, default=0)


def bench_config(args: argparse.Namespace):
    """The TrainConfig both sides build their networks and environments from."""

    # E environments per team size on both sides: no per-size shares or agent budgets; no
    # staggered first episodes (the wrapper's copies all start at step 0).
    over = [
        "train.torch_threads=1",
        "amp.enabled=false",
        "envs.team_size_share=null",
        "envs.agents_per_group=null",
        "envs.eval_team_sizes=[]",
        "envs.stagger_episodes=false",
        "ppo.task_reward_weight=1.0",
        "ppo.style_reward_weight=0.0",
        f"envs.body={args.body}",
        f"envs.tables=[{args.table}]",
        f"envs.envs_per_group={args.num_envs}",
        f"envs.team_sizes=[{','.join(map(str, args.team_sizes))}]",
        f"network.max_team_size={max(args.team_sizes)}",
        f"train.seed={args.seed}",
    ] + list(args.overrides)
    return load_config(args.preset, overrides=over)


class SamplingHost:
    """One worker process of the bench: hosts our Sampler and an RLlib MultiAgentEnvRunner
    for one team size at a time (wrapped with ray.remote(num_cpus=1) by `run`)."""

    def __init__(self, cfg_dict: dict, worker_index: int, num_workers: int, rllib_module: str):

        # deferred: torch: heavy, loaded only where this runs (the module imports without it)
        import torch

        logging.getLogger("teamhoi.config").setLevel(logging.ERROR)  # see `run`
        torch.set_num_threads(1)
        self.cfg = TrainConfig.from_dict(cfg_dict)
        self.worker_index = int(worker_index)  # 1-based, as EnvRunnerGroup numbers remote runners
        self.num_workers = int(num_workers)
        self.rllib_module = rllib_module
        self.sampler = None
        self.runner = None

    def build(self, team_size: int) -> dict:
        """Build both samplers for one team size; returns what the bench prints about them."""
        # deferred: mujoco, ray, torch: heavy, loaded only where this runs (the module imports without it)
        from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner

        from teamhoi.rl.rollout import Sampler

        if self.runner is not None:
            self.runner.stop()
        self.sampler = Sampler(self.cfg, actor_index=self.worker_index - 1, team_sizes=[team_size])
        self.runner = MultiAgentEnvRunner(
            config=self.rllib_config(team_size), worker_index=self.worker_index, num_workers=self.num_workers
        )
        self._instrument()
        module = self.runner.module["shared"]
        if self.rllib_module == "teamhoi":  # the same weights as our sampler's inference copy
            module.net.load_inference_state_dict(self.sampler.policy.inference_state_dict())
        import torch

        params = sum(p.numel() for p in module.parameters())
        ours = sum(p.numel() for p in self.sampler.policy.parameters())
        return {
            "pid": os.getpid(),
            "torch_threads": torch.get_num_threads(),
            "rllib_params": int(params),
            "ours_params": int(ours),
            "rllib_envs": int(self.runner.num_envs),
            "ours_envs": sum(g.num_envs for g in self.sampler.groups),
        }

    def rllib_config(self, team_size: int):
        # deferred: gymnasium, mujoco, ray, torch: heavy, loaded only where this runs (the module imports without it)
        from ray.rllib.algorithms.ppo import PPOConfig
        from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
        from ray.rllib.core.rl_module.rl_module import RLModuleSpec

        from teamhoi.integrations.rllib_env import TeamHOIMultiAgentEnv
        from teamhoi.rl.rollout import network_config

        cfg = self.cfg
        env_config = {
            "team_sizes": [team_size],
            "max_team_size": team_size,
            "table": cfg.envs.tables[0],
            "stage": cfg.envs.stage,
            "body": cfg.envs.body,
            "seed": cfg.seed,
            "episode_length": cfg.envs.episode_length,
        }
        if self.rllib_module == "teamhoi":
            from teamhoi.integrations.rllib_module import TeamHOIActorCriticModule, model_config_for

            net = network_config(cfg, self.sampler.obs_dims.proprio, self.sampler.action_dim)
            spec = RLModuleSpec(
                module_class=TeamHOIActorCriticModule,
                model_config=model_config_for(net, team_size, values_at_sampling=True),
            )
        else:
            spec = RLModuleSpec()  # PPO's default: DefaultPPOTorchRLModule, 256 x 256 MLP
        return (
            PPOConfig()
            .api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True)
            .environment(TeamHOIMultiAgentEnv, env_config=env_config)
            .env_runners(
                num_env_runners=self.num_workers,
                num_envs_per_env_runner=cfg.envs.envs_per_group,
                num_cpus_per_env_runner=1,
                rollout_fragment_length=cfg.ppo.horizon,
            )
            .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, *a, **k: "shared")
            .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={"shared": spec}))
        )

    def sample_ours(self, steps: int) -> tuple[int, float, float, float]:
        """(agent-steps, seconds in this call, in env steps, in network forwards)."""
        t0 = time.perf_counter()
        result = self.sampler.collect(horizon=steps)
        total = time.perf_counter() - t0
        return int(result.agent_steps), total, result.metrics["time/sim_s"], result.metrics["time/inference_s"]

    def sample_rllib(self, steps: int) -> tuple[int, float, float, float]:
        """As `sample_ours`; the env and network times from timers around the runner's
        vector-env step and MultiRLModule exploration forward (`_instrument`)."""
        self._clock = {"env": 0.0, "net": 0.0}
        t0 = time.perf_counter()
        episodes = self.runner.sample(num_timesteps=steps * self.runner.num_envs, explore=True)
        total = time.perf_counter() - t0
        return int(sum(e.agent_steps() for e in episodes)), total, self._clock["env"], self._clock["net"]

    def _instrument(self) -> None:
        """Time the runner's two big callees (instance attributes shadow the methods; only a
        perf_counter pair per call is added)."""
        self._clock = {"env": 0.0, "net": 0.0}

        def timed(fn, key):
            def wrapper(*a, **k):
                t0 = time.perf_counter()
                try:
                    return fn(*a, **k)
                finally:
                    self._clock[key] += time.perf_counter() - t0

            return wrapper

        self.runner.env.step = timed(self.runner.env.step, "env")
        self.runner.module.forward_exploration = timed(self.runner.module.forward_exploration, "net")


def _timed(hosts, method: str, steps: int) -> dict[str, float]:
    """One run of `method` on every host at once: agent-steps, driver wall time, and the
    hosts' summed seconds in the call, in env steps and in network forwards."""
    # deferred: ray: heavy, loaded only where this runs (the module imports without it)
    import ray

    t0 = time.perf_counter()
    parts = ray.get([getattr(h, method).remote(steps) for h in hosts])
    wall = time.perf_counter() - t0
    return {
        "steps": sum(p[0] for p in parts),
        "wall": wall,
        "host": sum(p[1] for p in parts),
        "env": sum(p[2] for p in parts),
        "net": sum(p[3] for p in parts),
    }


def _median_run(runs: list[dict[str, float]]) -> dict[str, float]:
    """The run of median wall time (its own breakdown, not a mix of runs)."""
    return sorted(runs, key=lambda r: r["wall"])[(len(runs) - 1) // 2]


def _per_kilo_step(run: dict[str, float]) -> tuple[float, float, float]:
    """Worker milliseconds per 1000 agent-steps in env steps, network forwards and the rest."""
    k = 1e6 / max(run["steps"], 1)
    return run["env"] * k, run["net"] * k, (run["host"] - run["env"] - run["net"]) * k


def run(args: argparse.Namespace) -> int:

    # deferred: ray: heavy, loaded only where this runs (the module imports without it)
    import ray

    logging.basicConfig(level=logging.WARNING)
    # Nothing is trained here: the config's training-size warnings (minibatch vs batch) are noise.
    logging.getLogger("teamhoi.config").setLevel(logging.ERROR)
    cfg = bench_config(args)
    t_start = time.perf_counter()
    ray.init(num_cpus=args.num_workers, include_dashboard=False, logging_level=logging.WARNING)
    try:
        remote_host = ray.remote(num_cpus=1)(SamplingHost)
        hosts = [
            remote_host.remote(cfg.to_dict(), i + 1, args.num_workers, args.rllib_module)
            for i in range(args.num_workers)
        ]
        rows = []
        for n in args.team_sizes:
            info = ray.get([h.build.remote(n) for h in hosts])
            _timed(hosts, "sample_ours", 2)  # warm-up: first-call allocations, torch kernels
            _timed(hosts, "sample_rllib", 2)
            ours, rllib = [], []
            for _ in range(args.repeats):
                ours.append(_timed(hosts, "sample_ours", args.steps))
                rllib.append(_timed(hosts, "sample_rllib", args.steps))
            rows.append({"n": n, "info": info[0], "ours": _median_run(ours), "rllib": _median_run(rllib)})
    finally:
        ray.shutdown()
    load = os.getloadavg()
    i0 = rows[0]["info"]
    print(
        f"bench rllib: body={args.body} table={args.table} preset={args.preset} stage={cfg.envs.stage} "
        f"workers={args.num_workers} (1 CPU, {i0['torch_threads']} torch thread each) "
        f"envs/worker={args.num_envs} steps/run={args.steps} repeats={args.repeats} (medians)"
    )
    print(
        f"ours: teamhoi Sampler, actor+critic per step ({i0['ours_params']} parameters); "
        f"rllib: MultiAgentEnvRunner, RLModule {args.rllib_module!r} ({i0['rllib_params']} parameters"
        + (
            ", the same network and weights, actor+critic per step)"
            if args.rllib_module == "teamhoi"
            else ", actor only during sampling)"
        )
    )
    print(f"{'':>3} {'agent-steps/s':^32}   {'worker ms per 1000 agent-steps: env / network / rest':^44}")
    print(f"{'n':>3} {'ours':>10} {'rllib':>10} {'ours/rllib':>10}   {'ours':^20}   {'rllib':^20}")
    for r in rows:
        o, rl = (r[k]["steps"] / r[k]["wall"] for k in ("ours", "rllib"))
        split = "   ".join("{:>6.0f} {:>6.0f} {:>6.0f}".format(*_per_kilo_step(r[k])) for k in ("ours", "rllib"))
        print(f"{r['n']:>3} {o:>10.1f} {rl:>10.1f} {o / rl:>10.3f}   {split}")
    print(
        "(env: CarryEnv steps, ours E environments per call, rllib the vector env's step over E one-episode "
        "copies; network: the policy forward; rest: ours buffers and noise, rllib connectors, action sampling "
        "and episode bookkeeping)"
    )
    ours = sum(r["ours"]["steps"] for r in rows) / sum(r["ours"]["wall"] for r in rows)
    rllib = sum(r["rllib"]["steps"] for r in rows) / sum(r["rllib"]["wall"] for r in rows)
    print(
        f"({os.cpu_count()} CPUs, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; "
        f"wall {time.perf_counter() - t_start:.0f} s)"
    )
    print(f"rllib: ours {ours:.1f} agent-steps/s, rllib {rllib:.1f}, ratio {ours / rllib:.3f}")
    return 0
