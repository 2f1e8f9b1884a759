"""`teamhoi bench pipeline`: end-to-end agent-steps per second of the local distributed mode
(Ray actors + gRPC learner/discriminator + Redis weights) against the single-process
trainer on the same machine and config (issue #5).

Both runs train `--iterations` iterations of the same preset; the figure of each is the
median over iterations (the first, warm-up iteration excluded) of agent samples per
iteration divided by the wall time between consecutive updates, so it includes rollout,
serialisation, transfer, the update and the weight round trip. The service runs
`--num-actors` actors, each holding every configured env group, so it simulates
num_actors times the environments of the single process: the ratio measures what the
distribution buys (or costs) on this machine.

Wire. The bytes per agent-step of each stream: measured by the services' received-bytes
counters during the service run, and, per team size of `--team-sizes` (default the preset's),
from one chunk collected by a sampler of that team size (`--wire-envs` environments,
`--wire-horizon` steps, default spec 8's 32) and encoded as the actor encodes it, beside
the same uncompressed and what its full columns / AMP windows would cost (the wire before
issue #27). Last line:
`wire: n=N learner X B, discriminator Y B per agent-step` for the largest team size.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import statistics
import time

import numpy as np

from teamhoi.commands.argtypes import positive_int, team_sizes
from teamhoi.config import load_config
from teamhoi.rl.wire import OBJECT_STATE_COLUMNS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="smoke", help="config preset (default: smoke)")
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)"
    )
    parser.add_argument("--iterations", type=int, default=6, help="iterations per run (default 6; first is warm-up)")
    parser.add_argument("--num-actors", type=int, default=2, help="rollout actors of the service run (default 2)")
    parser.add_argument("--output", default="runs/bench_pipeline", help="run folder root")
    parser.add_argument(
        "--team-sizes",
        type=team_sizes,
        default=None,
        metavar="N,N,...",
        help="team sizes of the wire figures (default: the preset's)",
    )
    parser.add_argument("--wire-envs", type=positive_int, default=2, help="environments of each wire chunk (default 2)")
    parser.add_argument("--wire-horizon", type=positive_int, default=32, help="steps of each wire chunk (default 32)")


def _median_rate(samples: list[float], seconds: list[float]) -> float:
    rates = [s / max(t, 1e-9) for s, t in zip(samples, seconds)]
    rates = rates[1:] if len(rates) > 1 else rates  # drop the warm-up iteration
    return float(statistics.median(rates))


def run_single_process(cfg) -> tuple[float, int]:
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.train.single_process import SingleProcessTrainer

    trainer = SingleProcessTrainer(cfg)
    samples: list[float] = []
    secs: list[float] = []
    for _ in range(cfg.iterations):
        t0 = time.perf_counter()
        m = trainer.iteration()
        secs.append(time.perf_counter() - t0)
        samples.append(float(m["samples"]) - sum(samples))
    return _median_rate(samples, secs), trainer.samples


def run_service(cfg, num_actors: int) -> tuple[float, int]:
    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    from services.run.launcher import ServiceRun
    from services.wire.settings import ServiceSettings

    run = ServiceRun(cfg, ServiceSettings(actor_metrics=False), [list(cfg.envs.team_sizes)] * num_actors)
    samples: list[float] = []
    secs: list[float] = []
    last = [0.0]

    def on_iteration(rec):
        now = time.perf_counter()
        samples.append(float(rec.metrics["samples"]) - sum(samples))
        secs.append(now - last[0])
        last[0] = now

    try:
        run.start()
        last[0] = time.perf_counter()
        run.run_until(cfg.iterations, on_iteration=on_iteration)
        total = run.samples
        wire = _wire_figures(run, num_actors, sum(secs[1:]) or sum(secs), len(secs) - 1 or len(secs))
    finally:
        run.stop()
    return _median_rate(samples, secs), total, wire


def _wire_figures(run, num_actors: int, seconds: float, iterations: int) -> dict[str, float]:
    """Bytes per message and per agent-step, messages/s per actor, from the services'
    Prometheus counters."""
    out = {}
    for svc in (run.learner, run.disc):
        if svc is None:
            continue
        reg = svc.metrics.registry
        n = reg.get_sample_value(f"teamhoi_{svc.name}_chunks_total", {"outcome": "accepted"}) or 0.0
        b = reg.get_sample_value(f"teamhoi_{svc.name}_received_bytes_total") or 0.0
        out[f"{svc.name} bytes/message"] = b / max(n, 1.0)
        out[f"{svc.name} bytes/agent-step"] = b / max(svc.counters.samples, 1)
        # messages of the timed iterations only (the first is warm-up)
        out[f"{svc.name} messages/s per actor"] = (
            (n * iterations / max(svc.counters.updates, 1)) / max(seconds, 1e-9) / num_actors
        )
    return out


def chunk_wire_bytes(cfg, team_size: int, num_envs: int, horizon: int) -> dict[str, float]:
    """Bytes per agent-step of one sampled chunk of `team_size`, per stream: as the actor
    sends it (`learner` / `discriminator`: object state / AMP frames, LZ4), the same
    uncompressed (`*_raw`), and the payload before issue #27 (`*_before`: full obs columns /
    AMP windows, raw)."""

    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    from services.wire.codec import ChunkMeta, amp_to_proto, chunk_to_proto
    from teamhoi.rl.rollout import Sampler

    sampler = Sampler(cfg, team_sizes=[team_size], num_envs=num_envs)
    chunk = sampler.collect(horizon=horizon).chunks[0]
    steps = chunk.num_agent_steps
    meta = ChunkMeta(actor_id="bench-0", env_group=f"n{team_size}/{chunk.table}")
    full = dataclasses.replace(chunk, **{name: None for name in OBJECT_STATE_COLUMNS})
    out = {
        "learner": chunk_to_proto(chunk, meta).ByteSize() / steps,
        "learner_raw": chunk_to_proto(chunk, meta, compress=False).ByteSize() / steps,
        "learner_before": chunk_to_proto(full, meta, compress=False).ByteSize() / steps,
        "discriminator": 0.0,
        "discriminator_raw": 0.0,
        "discriminator_before": 0.0,
    }
    if chunk.amp_windows is not None:
        out["discriminator"] = amp_to_proto(chunk, meta).ByteSize() / steps
        out["discriminator_raw"] = amp_to_proto(chunk, meta, compress=False).ByteSize() / steps
        out["discriminator_before"] = (
            np.asarray(chunk.amp_windows, np.float32).nbytes + np.asarray(chunk.np_dist_windows, np.float32).nbytes
        ) / steps
    return out


def print_wire_table(cfg, team_sizes: list[int], num_envs: int, horizon: int) -> None:

    cfg = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, max_team_size=max(team_sizes)))
    print(
        f"wire bytes per agent-step, one sampled chunk per team size (E={num_envs}, T={horizon}): "
        "before = full obs columns / AMP windows; raw = object state / AMP frames; sent = raw + LZ4"
    )
    print(
        f"{'n':>3} {'learner before':>15} {'raw':>7} {'sent':>7} {'discr. before':>14} {'raw':>7} {'sent':>7} "
        f"{'total sent':>11}"
    )
    last = None
    for n in team_sizes:
        b = chunk_wire_bytes(cfg, n, num_envs, horizon)
        print(
            f"{n:>3} {b['learner_before']:>15.1f} {b['learner_raw']:>7.1f} {b['learner']:>7.1f} "
            f"{b['discriminator_before']:>14.1f} {b['discriminator_raw']:>7.1f} {b['discriminator']:>7.1f} "
            f"{b['learner'] + b['discriminator']:>11.1f}"
        )
        last = (n, b["learner"], b["discriminator"])
    print(f"wire: n={last[0]} learner {last[1]:.0f} B, discriminator {last[2]:.0f} B per agent-step")


def run(args: argparse.Namespace) -> int:

    logging.basicConfig(level=logging.WARNING)
    # One torch thread per process in both runs unless overridden: Ray gives each actor one
    # CPU (OMP_NUM_THREADS=1), and on a small shared machine torch's default thread count makes
    # the single process several times slower, which would flatter the ratio.
    over = (
        ["train.torch_threads=1"]
        + list(args.overrides)
        + [f"train.iterations={args.iterations}", f"train.num_actors={args.num_actors}", "train.checkpoint_interval=0"]
    )
    cfg_sp = load_config(args.preset, overrides=over + [f"train.output_dir={args.output}/single_process"])
    cfg_svc = load_config(args.preset, overrides=over + [f"train.output_dir={args.output}/service"])
    sp_rate, sp_total = run_single_process(cfg_sp)
    svc_rate, svc_total, wire = run_service(cfg_svc, args.num_actors)
    print(f"{'mode':<16} {'agent-steps/s (median)':>24} {'samples':>10}")
    print(f"{'single-process':<16} {sp_rate:>24.1f} {sp_total:>10d}")
    print(f"{'local service':<16} {svc_rate:>24.1f} {svc_total:>10d}   ({args.num_actors} actors)")
    for k, v in wire.items():
        print(f"{k:<40} {v:>12.1f}")
    print(
        f"(preset {args.preset}, {args.iterations} iterations, torch_threads={cfg_sp.torch_threads}, "
        f"{os.cpu_count()} CPUs; medians excluding the first iteration)"
    )
    print(f"pipeline/single-process ratio: {svc_rate / sp_rate:.3f}")
    print_wire_table(cfg_sp, args.team_sizes or list(cfg_sp.envs.team_sizes), args.wire_envs, args.wire_horizon)
    return 0
