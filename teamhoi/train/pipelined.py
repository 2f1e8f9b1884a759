"""The pipelined trainer: the single-process trainer's loop with the sampler moved into a
child process, so that collecting iteration k + 1 overlaps the learner's update on
iteration k (two CPU cores busy instead of one).

    main process (learner)                 child process (sampler)
    ----------------------                 -----------------------
    send weights v0, "collect"      ->     collect batch 0 with v0
    receive batch 0                 <-
    "collect" (max_policy_lag 1)    ->     collect batch 1 with v0      } at the same
    update on batch 0 -> v1                                             } time
    receive batch 1; send v1, "collect" -> collect batch 2 with v1
    update on batch 1 -> v2 ...

With `max_policy_lag = 1` every batch is collected by the policy one version older than the
one it updates (the distributed service's `max_policy_lag` 1, sample-factory's "policy
lag"): PPO's probability ratio starts at pi_{k+1} / pi_k instead of 1 and its clipping
bounds the step as usual. With `max_policy_lag = 0` the child collects only after the newest
weights arrived: nothing overlaps and the run equals `SingleProcessTrainer` bit for bit
(tested), which is what makes this a faithful host of the same algorithm.

The child builds the same `Sampler(cfg)` (same env seeds, same action-noise generator) and
reports its `RunShape`; the main process builds the same `TrainerCore` from it as the
single-process trainer does (`teamhoi.train.core.build_learners`: same initial weights).
Messages travel over a `multiprocessing` pipe between two local processes (pickled numpy
chunks, ~20 MB per iteration for the mover preset); nothing else is shared.

Checkpoints hold what the single-process trainer's hold plus the batch in flight (the one
the sampler collected ahead), so a resumed pipelined run continues bit-exactly as well.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import signal
import time
import traceback
from typing import Any

import torch

from teamhoi.config import TrainConfig
from teamhoi.train import checkpoint as ckpt
from teamhoi.train.core import CoreHost, RunShape, TrainerCore, iteration_timing

log = logging.getLogger(__name__)

PIPELINE_LAGS = (0, 1)


def _sampler_process(conn, cfg_dict: dict, torch_threads: int) -> None:
    """Child process: owns one `Sampler` and answers the trainer's requests until "stop"."""
    # A terminal's Ctrl-C (and a SIGTERM to the process group) reaches this process too: the
    # trainer decides when to stop (it finishes the iteration and checkpoints the sampler's
    # state, teamhoi.train.interrupt); this process leaves on "stop" or when the pipe closes.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    try:
        torch.set_num_threads(max(1, torch_threads))
        # deferred: an optional dependency
        from teamhoi.rl.rollout import Sampler

        cfg = TrainConfig.from_dict(cfg_dict)
        sampler = Sampler(cfg)
        conn.send(("ready", RunShape.of_sampler(sampler)))
        while True:
            kind, payload = conn.recv()
            if kind == "collect":
                if payload.get("policy") is not None:
                    sampler.set_policy(payload["policy"], payload["policy_version"])
                if payload.get("discriminators") is not None:
                    sampler.set_discriminators(payload["discriminators"], payload["discriminator_version"])
                t0 = time.perf_counter()
                result = sampler.collect()
                conn.send(("result", (result, time.perf_counter() - t0)))
            elif kind == "get_state":
                conn.send(("state", sampler.state_dict()))
            elif kind == "set_state":
                sampler.load_state_dict(payload)
                conn.send(("ok", None))
            elif kind == "stop":
                conn.send(("ok", None))
                return
            else:
                raise ValueError(f"sampler process: unknown request {kind!r}")
    except Exception:  # report to the trainer instead of dying silently
        try:
            conn.send(("error", traceback.format_exc()))
        except Exception:
            pass


class PipelinedTrainer(CoreHost):
    """Same interface as `SingleProcessTrainer` (`iteration()`, `state_dict()`,
    `load_state_dict()`, `save()`, `close()`), the sampler in a child process."""

    def __init__(self, cfg: TrainConfig):
        if cfg.max_policy_lag not in PIPELINE_LAGS:
            raise ValueError(
                f"max_policy_lag={cfg.max_policy_lag}: the pipelined trainer overlaps one batch, "
                f"allowed values {list(PIPELINE_LAGS)} (0 = no overlap, 1 = collect while updating)"
            )
        self.lag = int(cfg.max_policy_lag)
        threads = cfg.torch_threads or 1
        torch.set_num_threads(threads)
        ctx = mp.get_context("spawn")  # no fork of a process that already runs torch / MuJoCo
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_sampler_process, args=(child, cfg.to_dict(), threads), name="teamhoi-sampler", daemon=True
        )
        self._proc.start()
        child.close()
        self.core = TrainerCore(cfg, self._expect("ready"))
        self._in_flight = False  # a collect request is out
        self._ready_result = None  # (SampleResult, collect seconds) received but not used yet

    # ------------------------------------------------------------------ messaging
    def _expect(self, kind: str):
        try:
            got, payload = self._conn.recv()
        except EOFError:
            self._proc.join(timeout=5)
            raise RuntimeError(
                f"sampler process exited (exit code {self._proc.exitcode}) without answering; "
                "a script that builds a PipelinedTrainer needs an `if __name__ == '__main__':` "
                "guard (the child is spawned)"
            ) from None
        if got == "error":
            raise RuntimeError(f"sampler process failed:\n{payload}")
        if got != kind:
            raise RuntimeError(f"sampler process answered {got!r}, expected {kind!r}")
        return payload

    def sync_sampler(self) -> None:
        """The newest weights travel with the next collect request: nothing to do now."""

    def _request_collect(self) -> None:
        policy, disc = self.core.weights()
        payload = {
            "policy": policy,
            "policy_version": self.policy_version,
            "discriminators": disc,
            "discriminator_version": self.discriminator_version,
        }
        self._conn.send(("collect", payload))
        self._in_flight = True

    def _receive(self):
        """The next batch: the one already drained (checkpoint), the one in flight, or a
        fresh one collected with the current weights (max_policy_lag 0, first iteration)."""
        if self._ready_result is not None:
            out, self._ready_result = self._ready_result, None
            return out
        if not self._in_flight:
            self._request_collect()
        out = self._expect("result")
        self._in_flight = False
        return out

    def _drain(self) -> None:
        """Receive the batch in flight (kept for the next iteration)."""
        if self._in_flight:
            self._ready_result = self._expect("result")
            self._in_flight = False

    # ------------------------------------------------------------------ one iteration
    def iteration(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        result, t_collect = self._receive()
        t_wait = time.perf_counter() - t0
        if self.lag == 1:
            # Collect the next batch with the current weights while the learner updates on
            # this one: that batch will be one version old when it is used.
            self._request_collect()
        lags = [self.policy_version - c.policy_version for c in result.chunks]
        metrics = self.core.learn(result)
        metrics.update(iteration_timing(result.agent_steps, t_collect, time.perf_counter() - t0))
        metrics.update({"policy_lag": float(max(lags)) if lags else 0.0, "time/wait_s": t_wait})
        return metrics

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """The single-process trainer's state plus the batch collected ahead (drained first,
        which changes timing only, not results)."""
        self._drain()
        self._conn.send(("get_state", None))
        state = self.core.state_dict(self._expect("state"))
        state["pending_batch"] = self._ready_result
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.core.load_learners(state)
        if self._in_flight:
            self._expect("result")  # discard: the checkpoint's batch replaces it
            self._in_flight = False
        self._conn.send(("set_state", state["sampler"]))
        self._expect("ok")
        self._ready_result = state.get("pending_batch")
        self.core.load_counters(state)

    def save(self, run_dir) -> Any:

        return ckpt.save_trainer_checkpoint(
            run_dir, self.iteration_count, self.state_dict(), keep=self.cfg.keep_checkpoints
        )

    def close(self) -> None:
        """Stop the sampler process (idempotent)."""
        if self._proc is None:
            return
        try:
            self._drain()
            self._conn.send(("stop", None))
            self._expect("ok")
        except (EOFError, OSError, RuntimeError) as exc:
            log.warning("sampler process did not stop cleanly: %s", exc)
        self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.kill()  # it ignores SIGTERM (_sampler_process)
            self._proc.join(timeout=10)
        self._proc = None

    def __enter__(self) -> PipelinedTrainer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
