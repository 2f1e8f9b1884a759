"""`teamhoi bench learner`: learner throughput of one training iteration (spec 6, 7, 8).

Measures, on CPU and on CUDA when present, the agent samples per second that one full
update consumes: a PPO update of the paper-sized actor and critic (spec 7) plus a
discriminator update of D_full and D_masked (spec 6), each with its epochs and minibatches.
The batch is synthetic but shaped like a humanoid rollout: P = 223, A = 28, horizon 32,
environment groups of several team sizes (teammate tokens (n-1, 9) per agent), AMP windows
(625) with about half the windows far from the table (D_full's share), actions and
log-probabilities produced by the policy itself so the probability ratios are realistic.

    learner samples/s = samples / (PPO update seconds + discriminator update seconds)

Medians over `--repeats` timed updates after a small warm-up update. Then (unless
`--no-peak`) one more, untimed update counts the FLOPs and the machine's fp32 matmul peak is
measured on the learner's GEMM shapes at the same thread count (`teamhoi.commands.bench_flops`);
the table's `fraction` is the timed update's achieved FLOP/s over that peak. On a CPU the
paper-sized networks cost about 3 M multiply-adds per agent sample and network (the
feed-forward layers of the backbone dominate), so the default batch is kept small. Last line:
`learner samples/s: X (device)` for the last device measured (CUDA when present).

`--replicas 1,2` measures the learner group instead (issue 27, `services.common.learner_group`):
for each K, K local replica processes with one torch thread each (K = 1: this process, no
group) update the same batch
(each its 1/K of every environment group: `--envs-per-group` must divide by K), reducing
over gloo. It prints samples/s per K, the fp32 matmul peak of one thread (GEMMs of the
networks' layer shapes) and the fraction of K times that peak the group achieves (FLOPs of
one update counted with torch's FlopCounterMode). Last line:
`learner scaling: K replicas R x one; fraction of peak F` for the largest K.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

AUTOCASTS = ("none", "bf16")  # teamhoi.rl.ppo.AUTOCASTS (not imported here: the CLI parses without torch)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--devices", "--device", dest="devices", default="auto",
                        help="comma list of torch devices, or 'auto' = cpu plus cuda when available")
    parser.add_argument("--autocast", choices=AUTOCASTS, default="none",
                        help="mixed precision of the learners' forward passes "
                             "(PPOConfig / AMPConfig.autocast)")
    parser.add_argument("--no-peak", dest="peak", action="store_false",
                        help="skip the FLOP count and the matmul-peak measurement (saves one update and ~10 s)")
    parser.add_argument("--team-sizes", default="2,3,4", help="team sizes of the env groups (one group each)")
    parser.add_argument("--envs-per-group", type=int, default=8,
                        help="environments per group (default 8: 2304 samples with team sizes 2,3,4)")
    parser.add_argument("--horizon", type=int, default=32, help="steps per environment (spec 8: 32)")
    parser.add_argument("--minibatch", type=int, default=4096, help="PPO and discriminator minibatch (agent samples)")
    parser.add_argument("--epochs", type=int, default=6, help="PPO and discriminator epochs (spec 8: 6)")
    parser.add_argument("--repeats", type=int, default=1, help="timed updates per device (median reported)")
    parser.add_argument("--demo-buffer", type=int, default=20_000,
                        help="demo buffer windows (spec: 200k; smaller here only to save memory and "
                             "start-up time, sampling cost does not depend on it)")
    parser.add_argument("--padding", choices=("zero", "mask"), default="zero", help="teammate padding mode")
    parser.add_argument("--max-team-size", type=int, default=8, help="network max_team_size")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch default)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--replicas", default="",
                        help="comma list of learner-group sizes (e.g. 1,2): measure K replica processes of one "
                             "torch thread each on CPU instead of --devices (issue 27)")


def _devices(spec: str) -> list[str]:
    import torch

    if spec == "auto":
        return ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    return [d.strip() for d in spec.split(",") if d.strip()]


def synthetic_chunks(model, team_sizes, E: int, T: int, rng: np.random.Generator, device):
    """Humanoid-shaped RolloutChunks whose actions / log-probs / values come from `model`."""
    import torch

    from teamhoi.nn.actor_critic import flatten_agent_obs
    from teamhoi.rl.batch import RolloutChunk

    P, A = model.cfg.proprio_dim, model.cfg.action_dim
    chunks = []
    g = torch.Generator(device="cpu").manual_seed(int(rng.integers(1 << 31)))
    for n in team_sizes:
        f = lambda *s: rng.standard_normal(s, dtype=np.float32)  # noqa: E731
        obs = dict(proprio=f(T, E, n, P), object=f(T, E, n, 201), goal=f(T, E, n, 3), teammates=f(T, E, n, n - 1, 9))
        with torch.no_grad():
            inp = flatten_agent_obs(obs["proprio"], obs["object"], obs["goal"], obs["teammates"], device=device)
            out = model.act(inp, generator=g if torch.device(device).type == "cpu" else None)
        rewards = rng.random((T, E, n), dtype=np.float32)
        np_dist = np.abs(rng.normal(1.2, 0.8, size=(T, E, n, 5))).astype(np.float32)
        chunks.append(RolloutChunk(
            team_size=n, table="square", policy_version=0, discriminator_version=0,
            obs_proprio=obs["proprio"], obs_object=obs["object"], obs_goal=obs["goal"], obs_teammates=obs["teammates"],
            actions=out.actions.cpu().numpy().reshape(T, E, n, A),
            log_probs=out.log_probs.cpu().numpy().reshape(T, E, n),
            values=out.values.cpu().numpy().reshape(T, E, n),
            task_rewards=rewards, style_rewards=rewards, rewards=rewards,
            dones=rng.random((T, E)) < 1.0 / 300.0,
            bootstrap_values=rng.random((E, n), dtype=np.float32),
            amp_windows=f(T, E, n, 625), np_dist_windows=np_dist,
        ))
    return chunks


def on_policy(chunks, version: int):
    """The chunks as collected by policy `version`: an on-policy update (spec 8's loss, no
    proximal re-evaluation of stale samples)."""
    from dataclasses import replace

    return [replace(c, policy_version=version) for c in chunks]


def bench_device(device: str, args: argparse.Namespace, team_sizes: list[int]) -> dict[str, float]:
    ppo, disc = _learners(args, device=device, autocast=args.autocast)
    rng = np.random.default_rng(args.seed)
    chunks = synthetic_chunks(ppo.model, team_sizes, args.envs_per_group, args.horizon, rng, ppo.device)
    samples = sum(c.num_agent_steps for c in chunks)
    # Warm-up (kernels, allocator, CUDA context) on a small batch, not timed.
    warm = synthetic_chunks(ppo.model, team_sizes[:1], 1, 4, rng, ppo.device)
    ppo.update(on_policy(warm, ppo.policy_version))
    disc.update_from_chunks(warm)
    t_ppo, t_disc = [], []
    for _ in range(args.repeats):
        chunks = on_policy(chunks, ppo.policy_version)
        t0 = time.perf_counter()
        ppo.update(chunks)  # synchronises CUDA before returning
        t1 = time.perf_counter()
        disc.update_from_chunks(chunks)
        t2 = time.perf_counter()
        t_ppo.append(t1 - t0)
        t_disc.append(t2 - t1)
    mp, md = statistics.median(t_ppo), statistics.median(t_disc)
    result = dict(samples=samples, ppo_s=mp, disc_s=md, ppo_sps=samples / mp, disc_sps=samples / md,
                  learner_sps=samples / (mp + md))
    if args.peak:
        result.update(efficiency_of(ppo, disc, on_policy(chunks, ppo.policy_version), mp + md,
                                    min(args.minibatch, samples), args.autocast))
    return result


def efficiency_of(ppo, disc, chunks, seconds: float, minibatch: int, autocast: str) -> dict[str, float]:
    """FLOPs, achieved FLOP/s, the matmul peak and the fraction of it (`bench_flops`)."""
    import torch

    from teamhoi.commands.bench_flops import update_efficiency

    eff = update_efficiency(ppo, disc, chunks, seconds, minibatch,
                            peak_dtype=torch.bfloat16 if autocast == "bf16" else torch.float32)
    best = eff.peak.best
    return dict(gflop=eff.flops / 1e9, gflops=eff.flops_per_s / 1e9, peak_gflops=eff.peak.flops_per_s / 1e9,
                peak_shape=f"{best.m}x{best.k}x{best.n}", fraction_of_peak=eff.fraction)


def run(args: argparse.Namespace) -> int:
    import torch

    if args.replicas:
        return run_group(args)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    team_sizes = [int(x) for x in args.team_sizes.split(",") if x.strip()]
    if not team_sizes or min(team_sizes) < 1 or max(team_sizes) > args.max_team_size:
        raise SystemExit(f"--team-sizes must be integers in 1..--max-team-size ({args.max_team_size}), got {args.team_sizes!r}")
    devices = _devices(args.devices)
    print(f"learner benchmark: team sizes {team_sizes}, {args.envs_per_group} envs/group, horizon {args.horizon}, "
          f"minibatch {args.minibatch}, epochs {args.epochs}, padding {args.padding}, autocast {args.autocast}, torch threads "
          f"{torch.get_num_threads()}, median of {args.repeats}")
    print(f"{'device':<8} {'samples':>8} {'ppo s':>8} {'disc s':>8} {'ppo sps':>9} {'disc sps':>9} {'learner sps':>12}")
    results = {}
    for dev in devices:
        r = bench_device(dev, args, team_sizes)
        results[dev] = r
        print(f"{dev:<8} {r['samples']:>8d} {r['ppo_s']:>8.2f} {r['disc_s']:>8.2f} {r['ppo_sps']:>9.0f} "
              f"{r['disc_sps']:>9.0f} {r['learner_sps']:>12.0f}", flush=True)
    if args.peak:
        print("FLOPs: matmul-class operators of one PPO + discriminator update, counted with "
              "torch.utils.flop_counter's formulas; peak: best torch.mm rate on the learner's GEMM shapes "
              "(teamhoi.commands.bench_flops)")
        print(f"{'device':<8} {'GFLOP':>8} {'GFLOP/s':>8} {'peak GFLOP/s':>13} {'peak shape':>16} {'fraction':>9}")
        for dev, r in results.items():
            print(f"{dev:<8} {r['gflop']:>8.1f} {r['gflops']:>8.1f} {r['peak_gflops']:>13.1f} {r['peak_shape']:>16} "
                  f"{r['fraction_of_peak']:>9.3f}")
        print(f"fraction of peak: {results[devices[-1]]['fraction_of_peak']:.3f} ({devices[-1]})")
    last = devices[-1]
    print(f"learner samples/s: {results[last]['learner_sps']:.0f} ({last})")
    return 0


# ---------------------------------------------------------------------------------------
# Learner group (`--replicas`, issue 27)


def _team_sizes(args: argparse.Namespace) -> list[int]:
    team_sizes = [int(x) for x in args.team_sizes.split(",") if x.strip()]
    if not team_sizes or min(team_sizes) < 1 or max(team_sizes) > args.max_team_size:
        raise SystemExit(f"--team-sizes must be integers in 1..--max-team-size ({args.max_team_size}), got {args.team_sizes!r}")
    return team_sizes


def _learners(args: argparse.Namespace, reducer=None, device: str = "cpu", autocast: str = "none"):
    """The benchmark's PPO and discriminator learners, for every mode of the bench (same
    seed: same weights everywhere): agent-sample minibatches, returns-only value
    statistics, grad-norm 1 (the learner's settings these figures were first taken with)."""
    import torch

    from teamhoi.nn.actor_critic import NetworkConfig
    from teamhoi.rl.amp import DiscriminatorLearner
    from teamhoi.rl.amp_config import AMPConfig
    from teamhoi.rl.ppo import PPOConfig, PPOLearner

    torch.manual_seed(args.seed)
    # The network and discriminator settings these figures were first taken with (torch init,
    # linear last tokeniser layer, proprioception normalised; discriminator steps by epochs,
    # grad-norm 1, torch's logit init), not the method's defaults.
    net = NetworkConfig(proprio_dim=223, action_dim=28, teammate_padding=args.padding, max_team_size=args.max_team_size,
                        init="torch", tokenizer_final_relu=False, obs_norm_parts=["proprio"])
    ppo = PPOLearner(net, PPOConfig(minibatch_size=args.minibatch, epochs=args.epochs, device=device, seed=args.seed,
                                    minibatch_unit="agent_samples", max_grad_norm=1.0, value_norm_update="returns",
                                    autocast=autocast), reducer=reducer)

    def demo(count, r):
        return r.standard_normal((count, 625), dtype=np.float32)

    disc = DiscriminatorLearner(
        AMPConfig(minibatch_size=args.minibatch, epochs=args.epochs, demo_buffer_size=args.demo_buffer,
                  device=device, seed=args.seed, autocast=autocast, schedule="epochs", max_grad_norm=1.0,
                  full_min_samples=0, logit_init_scale=None),
        demo, demo, reducer=reducer)
    return ppo, disc


def _group_replica(reducer, args: argparse.Namespace, team_sizes: list[int], out_path: str) -> None:
    """One replica of a benchmarked group: its share of every environment group, a warm-up
    update, then `--repeats` timed updates (rank 0 writes the times)."""
    import json

    K = int(reducer.world_size)
    ppo, disc = _learners(args, reducer)
    rng = np.random.default_rng(args.seed + 1000 * int(reducer.rank))
    chunks = synthetic_chunks(ppo.model, team_sizes, args.envs_per_group // K, args.horizon, rng, ppo.device)
    warm = synthetic_chunks(ppo.model, team_sizes[:1], 1, 4, rng, ppo.device)
    ppo.update(on_policy(warm, ppo.policy_version))
    disc.update_from_chunks(warm)
    times = []
    for _ in range(args.repeats):
        chunks = on_policy(chunks, ppo.policy_version)
        if K > 1:
            reducer.barrier()
        t0 = time.perf_counter()
        ppo.update(chunks)
        disc.update_from_chunks(chunks)
        times.append(time.perf_counter() - t0)
    if reducer.rank == 0:
        with open(out_path, "w") as f:
            json.dump({"seconds": statistics.median(times),
                       "samples": sum(c.num_agent_steps for c in chunks) * K}, f)


def group_flops_and_peak(args: argparse.Namespace, team_sizes: list[int]) -> tuple[float, float]:
    """FLOPs of one update of the whole benchmark batch (PPO + discriminator, counted by
    `bench_flops.counted_flops` on an untimed update, as the device bench counts them) and the
    one-thread fp32 matmul peak on the learner's GEMM shapes (`bench_flops.matmul_peak`)."""
    from teamhoi.commands.bench_flops import counted_flops, learner_gemm_shapes, matmul_peak

    ppo, disc = _learners(args)
    chunks = on_policy(synthetic_chunks(ppo.model, team_sizes, args.envs_per_group, args.horizon,
                                        np.random.default_rng(args.seed), ppo.device), ppo.policy_version)
    flops = counted_flops(lambda: ppo.update(chunks)) + counted_flops(lambda: disc.update_from_chunks(chunks))
    samples = sum(c.num_agent_steps for c in chunks)
    peak = matmul_peak(learner_gemm_shapes(ppo.net_cfg, min(args.minibatch, samples), disc.cfg.hidden_sizes), "cpu")
    return float(flops), float(peak.flops_per_s)


def run_group(args: argparse.Namespace) -> int:
    import json
    import tempfile

    import torch

    from services.common.learner_group import run_replicas

    team_sizes = _team_sizes(args)
    try:
        sizes = [int(x) for x in args.replicas.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"--replicas must be a comma list of integers >= 1, got {args.replicas!r}") from None
    if not sizes or min(sizes) < 1:
        raise SystemExit(f"--replicas must be a comma list of integers >= 1, got {args.replicas!r}")
    for K in sizes:
        if args.envs_per_group % K:
            raise SystemExit(f"--envs-per-group {args.envs_per_group} must be a multiple of every --replicas value "
                             f"(each replica takes 1/K of every environment group), got K = {K}")
    torch.set_num_threads(1)
    args = argparse.Namespace(**{k: v for k, v in vars(args).items() if not callable(v)})  # picklable for the replicas
    print(f"learner group benchmark: team sizes {team_sizes}, {args.envs_per_group} envs/group, horizon "
          f"{args.horizon}, minibatch {args.minibatch}, epochs {args.epochs}, padding {args.padding}, cpu, one torch "
          f"thread per replica, median of {args.repeats}", flush=True)
    flops, peak = group_flops_and_peak(args, team_sizes)
    print(f"update: {flops / 1e9:.1f} GFLOP; fp32 matmul peak of one thread: {peak / 1e9:.1f} GFLOP/s", flush=True)
    print(f"{'replicas':>8} {'samples':>8} {'update s':>9} {'samples/s':>10} {'x one':>6} {'frac of peak':>13}")
    rates: dict[int, float] = {}
    fractions: dict[int, float] = {}
    with tempfile.TemporaryDirectory(prefix="teamhoi-bench-group-") as tmp:
        for K in sizes:
            out = f"{tmp}/k{K}.json"
            if K == 1:  # one learner: this process (one thread), no group
                from teamhoi.nn.reducer import LOCAL

                _group_replica(LOCAL, args, team_sizes, out)
            else:
                run_replicas(_group_replica, K, args, team_sizes, out, threads=1)
            with open(out) as f:
                r = json.load(f)
            rates[K] = r["samples"] / r["seconds"]
            fractions[K] = flops / r["seconds"] / (K * peak)
            base = rates.get(1)
            ratio = f"{rates[K] / base:6.2f}" if base else f"{'-':>6}"
            print(f"{K:>8d} {r['samples']:>8d} {r['seconds']:>9.2f} {rates[K]:>10.0f} {ratio} {fractions[K]:>13.2f}",
                  flush=True)
    top = max(sizes)
    scale = f"{rates[top] / rates[1]:.2f}" if 1 in rates else "n/a (no K = 1 run)"
    print(f"learner scaling: {top} replicas {scale} x one; fraction of peak {fractions[top]:.2f}")
    return 0
