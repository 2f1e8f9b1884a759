"""`teamhoi bench learner`: learner throughput of one training iteration (spec 6, 7, 8).

Measures, on CPU and on CUDA when present, the agent samples per second that one full
update consumes: a PPO update of the paper-sized actor and critic (spec 7) plus a
discriminator update of D_full and D_masked (spec 6), each with its epochs and minibatches.
The batch is synthetic but shaped like a humanoid rollout: P = 223, A = 28, horizon 32,
environment groups of several team sizes (teammate tokens (n-1, 9) per agent), AMP windows
(625) of which about 8 % are far from the table (D_full's share: all 5 frames beyond 1 m),
actions and log-probabilities produced by the policy itself so the probability ratios are
realistic.

    learner samples/s = samples / (PPO update seconds + discriminator update seconds)

Medians over `--repeats` timed updates after an untimed warm-up update (`warm_up`: the PPO
learner's on the timed batch, the discriminators' on a small one). Then (unless
`--no-peak`) the last timed update is repeated under the FLOP counter from the state it
started in (a snapshot of both learners: the same minibatches and replay fill, so the
counted work is the timed work; the discriminator's rows double once its replay holds
windows) and the machine's fp32 matmul peak is measured on the learner's GEMM shapes at the
same thread count (`teamhoi.bench.flops`); the table's `fraction` is the timed
update's achieved FLOP/s over that peak. On a CPU the paper-sized networks cost about 3 M
multiply-adds per agent sample and network (the feed-forward layers of the backbone
dominate), so the default batch is kept small. Last line: `learner samples/s: X (device)`
for the last device measured (CUDA when present).

`--replicas 1,2` measures the learner group instead (issue 27, `services.update.learner_group`):
for each K, K fresh local processes with one torch thread each (K = 1: one learner, no
group, in a process started the same way) update the same batch (each its 1/K of every
environment group: `--envs-per-group` must divide by K), reducing over gloo. Per K it
prints samples/s, the FLOPs of the timed update (counted on a repeat of it, all replicas),
the fraction of K times one thread's fp32 matmul peak, and what explains the scaling on a
shared machine: the busiest replica's CPU seconds (`cpu x one`: the scaling if no replica
waited), the seconds a replica spent not running (waiting at an all-reduce or
descheduled), the GEMM peak K replicas reach at the same time (`gemm x one`: what K busy
cores give at all) and the CPU other processes took meanwhile (`other cores`, /proc/stat).
`--rounds R` measures every K R times in turn (K = 1, K = 2, K = 1, ...) and adds the
medians and the scaling of each round: on a shared machine the load drifts between runs.
Last line: `learner scaling: K replicas R x one; fraction of peak F (by CPU seconds C)` for
the largest K (medians over the rounds).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from dataclasses import replace

import numpy as np

from teamhoi.rl.amp_config import AMPConfig
from teamhoi.rl.batch import RolloutChunk

AUTOCASTS = ("none", "bf16")  # teamhoi.rl.ppo.AUTOCASTS (not imported here: the CLI parses without torch)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--devices",
        "--device",
        dest="devices",
        default="auto",
        help="comma list of torch devices, or 'auto' = cpu plus cuda when available",
    )
    parser.add_argument(
        "--autocast",
        choices=AUTOCASTS,
        default="none",
        help="mixed precision of the learners' forward passes (PPOConfig / AMPConfig.autocast)",
    )
    parser.add_argument(
        "--no-peak",
        dest="peak",
        action="store_false",
        help="skip the FLOP count and the matmul-peak measurement (saves one update and ~10 s)",
    )
    parser.add_argument("--team-sizes", default="2,3,4", help="team sizes of the env groups (one group each)")
    parser.add_argument(
        "--envs-per-group",
        type=int,
        default=8,
        help="environments per group (default 8: 2304 samples with team sizes 2,3,4)",
    )
    parser.add_argument("--horizon", type=int, default=32, help="steps per environment (spec 8: 32)")
    parser.add_argument("--minibatch", type=int, default=4096, help="PPO and discriminator minibatch (agent samples)")
    parser.add_argument("--epochs", type=int, default=6, help="PPO and discriminator epochs (spec 8: 6)")
    parser.add_argument("--repeats", type=int, default=1, help="timed updates per device (median reported)")
    parser.add_argument(
        "--demo-buffer",
        type=int,
        default=20_000,
        help="demo buffer windows (spec: 200k; smaller here only to save memory and "
        "start-up time, sampling cost does not depend on it)",
    )
    parser.add_argument("--padding", choices=("zero", "mask"), default="zero", help="teammate padding mode")
    parser.add_argument("--max-team-size", type=int, default=8, help="network max_team_size")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch default)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--replicas",
        default="",
        help="comma list of learner-group sizes (e.g. 1,2): measure K replica processes of one "
        "torch thread each on CPU instead of --devices (issue 27)",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="--replicas: measure every K this many times, in turn (K=1, K=2, K=1, ...), and "
        "report medians over the rounds: on a shared machine load drifts between runs",
    )


def _devices(spec: str) -> list[str]:
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    import torch

    if spec == "auto":
        return ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    return [d.strip() for d in spec.split(",") if d.strip()]


def synthetic_chunks(model, team_sizes, E: int, T: int, rng: np.random.Generator, device):
    """Humanoid-shaped RolloutChunks whose actions / log-probs / values come from `model`."""
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    import torch

    from teamhoi.nn.actor_critic import flatten_agent_obs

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
        chunks.append(
            RolloutChunk(
                team_size=n,
                table="square",
                policy_version=0,
                discriminator_version=0,
                obs_proprio=obs["proprio"],
                obs_object=obs["object"],
                obs_goal=obs["goal"],
                obs_teammates=obs["teammates"],
                actions=out.actions.cpu().numpy().reshape(T, E, n, A),
                log_probs=out.log_probs.cpu().numpy().reshape(T, E, n),
                values=out.values.cpu().numpy().reshape(T, E, n),
                task_rewards=rewards,
                style_rewards=rewards,
                rewards=rewards,
                dones=rng.random((T, E)) < 1.0 / 300.0,
                bootstrap_values=rng.random((E, n), dtype=np.float32),
                amp_windows=f(T, E, n, 625),
                np_dist_windows=np_dist,
            )
        )
    return chunks


def on_policy(chunks, version: int):
    """The chunks as collected by policy `version`: an on-policy update (spec 8's loss, no
    proximal re-evaluation of stale samples)."""

    return [replace(c, policy_version=version) for c in chunks]


def warm_up(ppo, disc, chunks, team_sizes: list[int], rng: np.random.Generator) -> None:
    """The untimed update before the timed ones (kernels, allocator, CUDA context): the PPO
    learner on the timed batch itself, the discriminators on a small batch.

    Why the PPO learner on the full batch: its first update at a minibatch size touches that
    minibatch's activation and gradient memory (about 0.7 GB at the 4,096-sample default)
    for the first time, and the kernel's page faults were 0.7 of its 9.2 CPU s (issue 36,
    one thread: 190 k minor faults in the first full-size update after a small warm-up, 11 k
    in the second, none from the third, with `keep_freed_memory`); a learner service pays
    that once, on its first iteration, so the timed update is the second one, as every later
    one. The discriminators' first update faults little (1.4 k) and a small warm-up leaves
    their replay as it was, so their timed work (and FLOPs) are those of earlier figures."""
    ppo.update(on_policy(chunks, ppo.policy_version))
    disc.update_from_chunks(synthetic_chunks(ppo.model, team_sizes[:1], 1, 4, rng, ppo.device))


def bench_device(device: str, args: argparse.Namespace, team_sizes: list[int]) -> dict[str, float]:
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.bench.flops import learner_snapshot

    ppo, disc = _learners(args, device=device, autocast=args.autocast)
    rng = np.random.default_rng(args.seed)
    chunks = synthetic_chunks(ppo.model, team_sizes, args.envs_per_group, args.horizon, rng, ppo.device)
    samples = sum(c.num_agent_steps for c in chunks)
    warm_up(ppo, disc, chunks, team_sizes, rng)
    t_ppo, t_disc = [], []
    before = None
    for _ in range(args.repeats):
        chunks = on_policy(chunks, ppo.policy_version)
        if args.peak:  # the state the last timed update starts from: its FLOPs are counted on a repeat of it
            before = learner_snapshot(ppo, disc)
        t0 = time.perf_counter()
        ppo.update(chunks)  # synchronises CUDA before returning
        t1 = time.perf_counter()
        disc.update_from_chunks(chunks)
        t2 = time.perf_counter()
        t_ppo.append(t1 - t0)
        t_disc.append(t2 - t1)
    mp, md = statistics.median(t_ppo), statistics.median(t_disc)
    result = dict(
        samples=samples,
        ppo_s=mp,
        disc_s=md,
        ppo_sps=samples / mp,
        disc_sps=samples / md,
        learner_sps=samples / (mp + md),
    )
    if args.peak:
        result.update(efficiency_of(ppo, disc, chunks, mp + md, min(args.minibatch, samples), args.autocast, before))
    return result


def efficiency_of(
    ppo, disc, chunks, seconds: float, minibatch: int, autocast: str, before: list[dict] | None = None
) -> dict[str, float]:
    """FLOPs of the timed update that started from `before` (`bench_flops.update_efficiency`),
    achieved FLOP/s, the matmul peak and the fraction of it."""
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    import torch

    from teamhoi.bench.flops import update_efficiency

    eff = update_efficiency(
        ppo,
        disc,
        chunks,
        seconds,
        minibatch,
        peak_dtype=torch.bfloat16 if autocast == "bf16" else torch.float32,
        before=before,
    )
    best = eff.peak.best
    return dict(
        gflop=eff.flops / 1e9,
        gflops=eff.flops_per_s / 1e9,
        peak_gflops=eff.peak.flops_per_s / 1e9,
        peak_shape=f"{best.m}x{best.k}x{best.n}",
        fraction_of_peak=eff.fraction,
    )


def run(args: argparse.Namespace) -> int:
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    import torch

    if args.replicas:
        return run_group(args)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    team_sizes = [int(x) for x in args.team_sizes.split(",") if x.strip()]
    if not team_sizes or min(team_sizes) < 1 or max(team_sizes) > args.max_team_size:
        raise SystemExit(
            f"--team-sizes must be integers in 1..--max-team-size ({args.max_team_size}), got {args.team_sizes!r}"
        )
    devices = _devices(args.devices)
    print(
        f"learner benchmark: team sizes {team_sizes}, {args.envs_per_group} envs/group, horizon {args.horizon}, "
        f"minibatch {args.minibatch}, epochs {args.epochs}, padding {args.padding}, autocast {args.autocast}, torch threads "
        f"{torch.get_num_threads()}, median of {args.repeats}"
    )
    print(f"{'device':<8} {'samples':>8} {'ppo s':>8} {'disc s':>8} {'ppo sps':>9} {'disc sps':>9} {'learner sps':>12}")
    results = {}
    for dev in devices:
        r = bench_device(dev, args, team_sizes)
        results[dev] = r
        print(
            f"{dev:<8} {r['samples']:>8d} {r['ppo_s']:>8.2f} {r['disc_s']:>8.2f} {r['ppo_sps']:>9.0f} "
            f"{r['disc_sps']:>9.0f} {r['learner_sps']:>12.0f}",
            flush=True,
        )
    if args.peak:
        print(
            "FLOPs: matmul-class operators of one PPO + discriminator update, counted with "
            "torch.utils.flop_counter's formulas; peak: best torch.mm rate on the learner's GEMM shapes "
            "(teamhoi.bench.flops)"
        )
        print(f"{'device':<8} {'GFLOP':>8} {'GFLOP/s':>8} {'peak GFLOP/s':>13} {'peak shape':>16} {'fraction':>9}")
        for dev, r in results.items():
            print(
                f"{dev:<8} {r['gflop']:>8.1f} {r['gflops']:>8.1f} {r['peak_gflops']:>13.1f} {r['peak_shape']:>16} "
                f"{r['fraction_of_peak']:>9.3f}"
            )
        print(f"fraction of peak: {results[devices[-1]]['fraction_of_peak']:.3f} ({devices[-1]})")
    last = devices[-1]
    print(f"learner samples/s: {results[last]['learner_sps']:.0f} ({last})")
    return 0


# ---------------------------------------------------------------------------------------
# Learner group (`--replicas`, issue 27)


def _team_sizes(args: argparse.Namespace) -> list[int]:
    team_sizes = [int(x) for x in args.team_sizes.split(",") if x.strip()]
    if not team_sizes or min(team_sizes) < 1 or max(team_sizes) > args.max_team_size:
        raise SystemExit(
            f"--team-sizes must be integers in 1..--max-team-size ({args.max_team_size}), got {args.team_sizes!r}"
        )
    return team_sizes


def _learners(args: argparse.Namespace, reducer=None, device: str = "cpu", autocast: str = "none"):
    """The benchmark's PPO and discriminator learners, for every mode of the bench (same
    seed: same weights everywhere): agent-sample minibatches, returns-only value
    statistics, grad-norm 1 (the learner's settings these figures were first taken with)."""
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    import torch

    from teamhoi.rl.amp import DiscriminatorLearner
    from teamhoi.rl.ppo import PPOConfig, PPOLearner

    torch.manual_seed(args.seed)
    ppo = PPOLearner(
        _network_config(args),
        PPOConfig(
            minibatch_size=args.minibatch,
            epochs=args.epochs,
            device=device,
            seed=args.seed,
            minibatch_unit="agent_samples",
            max_grad_norm=1.0,
            value_norm_update="returns",
            autocast=autocast,
        ),
        reducer=reducer,
    )

    def demo(count, r):
        return r.standard_normal((count, 625), dtype=np.float32)

    disc = DiscriminatorLearner(
        AMPConfig(
            minibatch_size=args.minibatch,
            epochs=args.epochs,
            demo_buffer_size=args.demo_buffer,
            device=device,
            seed=args.seed,
            autocast=autocast,
            schedule="epochs",
            max_grad_norm=1.0,
            full_min_samples=0,
            logit_init_scale=None,
        ),
        demo,
        demo,
        reducer=reducer,
    )
    return ppo, disc


def machine_cpu_seconds() -> tuple[float, float] | None:
    """(busy, steal): CPU seconds of the whole machine since boot, all cores together, from
    /proc/stat (busy = user + nice + system + irq + softirq; steal = time the hypervisor
    ran something else on this machine's virtual cores); None without /proc/stat."""
    try:
        with open("/proc/stat") as f:
            head = f.readline().split()
    except OSError:
        return None
    if len(head) < 9 or head[0] != "cpu":
        return None
    user, nice, system, _idle, _iowait, irq, softirq, steal = (int(x) for x in head[1:9])
    hz = float(os.sysconf("SC_CLK_TCK"))
    return (user + nice + system + irq + softirq) / hz, steal / hz


def _per_replica(reducer, values: list[float]) -> list[list[float]]:
    """Every replica's `values`, in rank order (one reduction)."""
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    import torch

    table = torch.zeros(int(reducer.world_size), len(values), dtype=torch.float64)
    table[int(reducer.rank)] = torch.tensor([float(v) for v in values], dtype=torch.float64)
    return reducer.sum_(table).tolist()


def _group_replica(reducer, args: argparse.Namespace, team_sizes: list[int], out_path: str) -> None:
    """One replica of a benchmarked group (K = 1: one learner, no group): its share of every
    environment group, the warm-up update (`warm_up`), then `--repeats` timed updates, each measured in
    wall and CPU seconds on every replica and in CPU seconds of the whole machine; with
    --peak, the last timed update once more under the FLOP counter (every replica restored
    to the state it started from) and then the one-thread matmul peak measured by every
    replica at once. Rank 0 writes the figures."""

    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.bench.flops import (
        learner_gemm_shapes,
        learner_snapshot,
        matmul_peak,
        restore_learners,
        update_flops,
    )

    K = int(reducer.world_size)
    ppo, disc = _learners(args, reducer if K > 1 else None)
    rng = np.random.default_rng(args.seed + 1000 * int(reducer.rank))
    chunks = synthetic_chunks(ppo.model, team_sizes, args.envs_per_group // K, args.horizon, rng, ppo.device)
    samples = sum(c.num_agent_steps for c in chunks) * K
    warm_up(ppo, disc, chunks, team_sizes, rng)
    updates = []  # per timed update: (wall s, CPU s, machine busy s, machine steal s) of every replica
    before = None
    for _ in range(args.repeats):
        chunks = on_policy(chunks, ppo.policy_version)
        if args.peak:
            before = learner_snapshot(ppo, disc)
        if K > 1:
            reducer.barrier()
        m0, c0, t0 = machine_cpu_seconds(), time.process_time(), time.perf_counter()
        ppo.update(chunks)
        disc.update_from_chunks(chunks)
        t1, c1, m1 = time.perf_counter(), time.process_time(), machine_cpu_seconds()
        busy, steal = (m1[0] - m0[0], m1[1] - m0[1]) if m0 and m1 else (float("nan"), float("nan"))
        updates.append(_per_replica(reducer, [t1 - t0, c1 - c0, busy, steal]))
    figures = dict(samples=samples)
    # Rank 0's wall clock; the others' CPU seconds; the machine seen by rank 0 over its window.
    figures["seconds"] = statistics.median(u[0][0] for u in updates)
    figures["cpu_seconds"] = statistics.median(max(r[1] for r in u) for u in updates)
    figures["idle_seconds"] = statistics.median(statistics.fmean(r[0] - r[1] for r in u) for u in updates)
    figures["other_cores"] = statistics.median((u[0][2] - sum(r[1] for r in u) + u[0][3]) / u[0][0] for u in updates)
    if args.peak:
        restore_learners([ppo, disc], before)
        figures["flops"] = sum(r[0] for r in _per_replica(reducer, [update_flops(ppo, disc, chunks)]))
        shapes = learner_gemm_shapes(ppo.net_cfg, min(args.minibatch, samples), disc.cfg.hidden_sizes)
        if K > 1:
            reducer.barrier()
        figures["peak_each"] = statistics.fmean(r[0] for r in _per_replica(reducer, [matmul_peak(shapes).flops_per_s]))
    if reducer.rank == 0:
        with open(out_path, "w") as f:
            json.dump(figures, f)


def _network_config(args: argparse.Namespace):
    """The paper-sized network with the settings these figures were first taken with (torch
    init, linear last tokeniser layer, proprioception normalised), not the method's defaults;
    same FLOPs either way."""
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.nn.actor_critic import NetworkConfig

    return NetworkConfig(
        proprio_dim=223,
        action_dim=28,
        teammate_padding=args.padding,
        max_team_size=args.max_team_size,
        init="torch",
        tokenizer_final_relu=False,
        obs_norm_parts=["proprio"],
    )


GROUP_LEGEND = """\
  update s     rank 0's wall seconds of one update (PPO + discriminators; median of --repeats)
  GFLOP        counted on a repeat of that update from the same state (bench_flops), all replicas
  frac of peak GFLOP / update s / (K x the one-thread matmul peak above)
  cpu frac     GFLOP / cpu s / (K x that peak): the fraction by CPU seconds, which other processes
               on the machine inflate less than the wall seconds (a replica waiting or descheduled
               costs it nothing)
  cpu s        CPU seconds of the busiest replica in the update (all its threads, gloo's included)
  idle s       update s minus a replica's CPU seconds, mean over replicas: waiting for the others at
               an all-reduce, or runnable but descheduled (other processes, hypervisor steal)
  cpu x one    K = 1's cpu s / this cpu s: the scaling the group would reach if no replica waited
  gemm x one   K x the one-thread matmul peak that K replicas measure at the same time, over the
               peak of one thread alone: what K busy cores of this machine give on GEMMs alone
  other cores  CPU that other processes (and the hypervisor's steal) took during the update, in
               cores (/proc/stat); K replicas need K free cores, so above ~0.1 the figures are not
               those of a quiet machine"""


def peak_fraction(flops: float, seconds: float, K: int, peak: float) -> float:
    """The fraction of K threads' matmul peak that `flops` in `seconds` reach: by wall seconds,
    or by the busiest replica's CPU seconds (the figure of a replica that neither waited nor
    was descheduled; the replicas advance in lockstep, so the busiest one sets the pace)."""
    return flops / seconds / (K * peak)


def _group_row(K: int, r: dict, one: dict | None, counted: dict, peak: float | None) -> str:
    """One row of the group table: figures `r` of K replicas, `one` those of K = 1 (None:
    not measured), `counted` the run of this K that holds its FLOPs and concurrent peak."""
    rate = r["samples"] / r["seconds"]
    ratio = f"{rate / (one['samples'] / one['seconds']):6.2f}" if one else f"{'-':>6}"
    cpu_ratio = f"{one['cpu_seconds'] / r['cpu_seconds']:9.2f}" if one else f"{'-':>9}"
    if peak is not None and "flops" in counted:
        flop_cols = (
            f"{counted['flops'] / 1e9:>7.1f} {peak_fraction(counted['flops'], r['seconds'], K, peak):>12.2f} "
            f"{peak_fraction(counted['flops'], r['cpu_seconds'], K, peak):>8.2f}"
        )
        gemm = f"{K * counted['peak_each'] / peak:>10.2f}"
    else:
        flop_cols, gemm = f"{'-':>7} {'-':>12} {'-':>8}", f"{'-':>10}"
    return (
        f"{K:>8d} {r['samples']:>8d} {r['seconds']:>9.2f} {rate:>10.0f} {ratio} {flop_cols} "
        f"{r['cpu_seconds']:>6.2f} {r['idle_seconds']:>6.2f} {cpu_ratio} {gemm} {r['other_cores']:>11.2f}"
    )


def run_group(args: argparse.Namespace) -> int:

    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    import torch

    from services.update.learner_group import run_replicas
    from teamhoi.bench.flops import learner_gemm_shapes, matmul_peak

    team_sizes = _team_sizes(args)
    try:
        sizes = [int(x) for x in args.replicas.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"--replicas must be a comma list of integers >= 1, got {args.replicas!r}") from None
    if not sizes or min(sizes) < 1:
        raise SystemExit(f"--replicas must be a comma list of integers >= 1, got {args.replicas!r}")
    if args.rounds < 1:
        raise SystemExit(f"--rounds must be an integer >= 1, got {args.rounds}")
    for K in sizes:
        if args.envs_per_group % K:
            raise SystemExit(
                f"--envs-per-group {args.envs_per_group} must be a multiple of every --replicas value "
                f"(each replica takes 1/K of every environment group), got K = {K}"
            )
    torch.set_num_threads(1)
    args = argparse.Namespace(**{k: v for k, v in vars(args).items() if not callable(v)})  # picklable for the replicas
    cores = os.cpu_count() or 0
    print(
        f"learner group benchmark: team sizes {team_sizes}, {args.envs_per_group} envs/group, horizon "
        f"{args.horizon}, minibatch {args.minibatch}, epochs {args.epochs}, padding {args.padding}, cpu ({cores} "
        f"cores), one torch thread per replica, every K in fresh processes, median of {args.repeats}",
        flush=True,
    )
    if max(sizes) > cores:
        print(f"warning: {max(sizes)} replicas on {cores} cores: replicas share cores, the scaling is not the group's")
    peak = None
    if args.peak:
        samples = args.envs_per_group * args.horizon * sum(team_sizes)
        shapes = learner_gemm_shapes(_network_config(args), min(args.minibatch, samples), AMPConfig().hidden_sizes)
        peak = matmul_peak(shapes).flops_per_s
        print(
            f"fp32 matmul peak of one thread alone (best over the learner's GEMM shapes): {peak / 1e9:.1f} GFLOP/s",
            flush=True,
        )
    print(GROUP_LEGEND)
    print(
        f"{'replicas':>8} {'samples':>8} {'update s':>9} {'samples/s':>10} {'x one':>6} {'GFLOP':>7} "
        f"{'frac of peak':>12} {'cpu frac':>8} {'cpu s':>6} {'idle s':>6} {'cpu x one':>9} {'gemm x one':>10} {'other cores':>11}"
    )
    runs: dict[int, list[dict]] = {K: [] for K in sizes}
    with tempfile.TemporaryDirectory(prefix="teamhoi-bench-group-") as tmp:
        for rnd in range(args.rounds):
            # FLOPs and the concurrent peak once (round 1): the work of a K does not change.
            round_args = argparse.Namespace(**{**vars(args), "peak": args.peak and rnd == 0})
            if args.rounds > 1:
                print(f"round {rnd + 1} of {args.rounds}", flush=True)
            for K in sizes:
                # K = 1 too: one learner (no group) in a fresh process started like the replicas
                # (one intra-op thread before torch loads), not in this one.
                out = f"{tmp}/r{rnd}k{K}.json"
                run_replicas(_group_replica, K, round_args, team_sizes, out, threads=1)
                with open(out) as f:
                    runs[K].append(json.load(f))
                one = runs[1][rnd] if len(runs.get(1, [])) > rnd else None  # K = 1 of this round
                print(_group_row(K, runs[K][-1], one, runs[K][0], peak), flush=True)
    if args.rounds > 1:
        print(
            f"median of the {args.rounds} rounds (every round measures every K in turn, so the machine's drifts "
            "reach every K alike):"
        )
        for K in sizes:
            med = {
                k: statistics.median(r[k] for r in runs[K])
                for k in ("seconds", "cpu_seconds", "idle_seconds", "other_cores")
            }
            med["samples"] = runs[K][0]["samples"]
            base = None
            if 1 in runs:
                base = {k: statistics.median(r[k] for r in runs[1]) for k in ("seconds", "cpu_seconds")}
                base["samples"] = runs[1][0]["samples"]
            print(_group_row(K, med, base, runs[K][0], peak))
    top = max(sizes)
    seconds = {K: statistics.median(r["seconds"] for r in runs[K]) for K in sizes}
    rate = {K: runs[K][0]["samples"] / seconds[K] for K in sizes}
    if 1 in runs and args.rounds > 1:
        per_round = ", ".join(
            f"{b['seconds'] / a['seconds'] * a['samples'] / b['samples']:.2f}" for a, b in zip(runs[top], runs[1])
        )
        print(f"scaling of {top} replicas in each round: {per_round}")
    scale = f"{rate[top] / rate[1]:.2f}" if 1 in rate else "n/a (no K = 1 run)"
    frac = "n/a (--no-peak)"
    if peak is not None:
        cpu_s = statistics.median(r["cpu_seconds"] for r in runs[top])
        frac = (
            f"{peak_fraction(runs[top][0]['flops'], seconds[top], top, peak):.2f} "
            f"(by CPU seconds {peak_fraction(runs[top][0]['flops'], cpu_s, top, peak):.2f})"
        )
    print(f"learner scaling: {top} replicas {scale} x one; fraction of peak {frac}")
    return 0
