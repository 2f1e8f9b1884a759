"""Benchmarks and learning tests: experiments about the product, kept apart from it.

One module per `teamhoi bench NAME` (the registry is `BENCHMARKS` below): `env` (environment
step vs raw mj_step), `learner` (PPO + discriminator update rate, with `flops`, its FLOP
counts and matmul peak), `mover` (`mover-formation`: the formation learning test with the
point-mass mover body), `pipeline` (local distributed mode vs the single-process trainer) and
`rllib` (this project's sampler vs stock RLlib runners), `mover_carry` (`mover-carry`: the curriculum on movers and the carry SR on the paper's grid, beside CooHOI* with `--baseline coohoi`), `carry_report` (`mover-carry-report`: its folder as docs/results/ artefacts), `ingest` (the services' CPU per
agent-step fed by fake actors) and `fanout` (Redis egress per weight version, N readers on M
nodes).

Each module defines `add_arguments(parser)` and `run(args) -> int`, prints its figures as a
table and ends with one summary line (named in its issue). The product (teamhoi.train,
teamhoi.rl, services) imports nothing from here; `teamhoi.commands.bench` only builds the
subcommands from `BENCHMARKS` and dispatches to the module's `run`.
"""

from __future__ import annotations

# `teamhoi bench` subcommand -> (module under teamhoi.bench, one-line help)
BENCHMARKS: dict[str, tuple[str, str]] = {
    "env": ("env", "environment step vs raw mj_step, agent-steps/s per team size"),
    "fanout": ("fanout", "Redis egress, peak memory and clients per weight version, N actors on M nodes"),
    "ingest": ("ingest", "learner + discriminator service CPU per agent-step and p99 Submit, fake actors"),
    "learner": ("learner", "PPO + discriminator update samples/s (CPU, and CUDA when present)"),
    "mover-carry": (
        "mover_carry",
        "learning test: the curriculum on movers, carry SR on the paper's grid; --baseline coohoi (issue 35)",
    ),
    "mover-carry-report": (
        "carry_report",
        "a finished mover-carry folder as docs/results/ artefacts: table, curves, frame strip; --ship (issue 35)",
    ),
    "mover-formation": ("mover", "learning test: formation reward with mover bodies, n = 2..6 and zero-shot 8"),
    "pipeline": ("pipeline", "local distributed mode vs single-process trainer, agent-steps/s"),
    "rllib": ("rllib", "this project's sampler vs stock RLlib MultiAgentEnvRunners, agent-steps/s"),
}
