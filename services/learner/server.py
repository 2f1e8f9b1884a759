"""The learner service: gRPC `teamhoi.v1.Learner` around `teamhoi.rl.ppo.PPOLearner`.

Actors register, stream `TrajectoryChunk`s, and wait for the next policy version in Redis.
Per batch (one chunk from every registered (actor, env group), `BatchAssembler`):
`PPOLearner.update(chunks)` (GAE, advantages normalised per team size, spec 8; clipped
PPO), checkpoint when due, publish the new inference weights as version v+1. With
`max_policy_lag` 0 every accepted chunk is on-policy (synchronous PPO).

Poisoning guard (docs/reliability.md, issue 32 item 3): before an update every chunk is
measured against the observation normaliser (`ObservationNormalizer.outlier_scores`): a chunk
whose observations stray more than OUTLIER_Z floored standard deviations (RMS over the chunk,
on any element; the floor is OUTLIER_FLOOR of the element's physical bound) is dropped from
the update and counted (teamhoi_learner_outlier_chunks_total, stat service/outlier_chunks),
the round goes on with the others. Honest rollouts score below about 5 (measured, tests), so
the guard is inactive for honest data and the service's updates equal the single-process
trainer's, which has no such guard; before the first update the normaliser has no
statistics and only the value bounds apply.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

import grpc

from services.update.chunk_service import ChunkService
from services.update.learners import episode_ends_of_batch
from services.update.shard_ingress import (
    HeldChunk,
    OwnerMap,
    Submitted,
    decode_learner_chunk,
    outlier_floors,
    worst_outlier,
)
from services.weights.weight_store import WeightStore, cast_for_inference
from services.wire.grpc_util import LEARNER_SERVICE, add_unary_service
from services.wire.limits import InputLimits, MetricNames, message_limit, service_chunk_spec
from services.wire.proto import service_pb2
from services.wire.settings import ServiceSettings
from teamhoi.config import LARGE_CLUSTER_ACTORS
from teamhoi.train.checkpoint import CheckpointWriter, checkpoint_state
from teamhoi.train.core import PolicyLearning

log = logging.getLogger(__name__)

OUTLIER_Z = 8.0  # honest chunks score <= ~5 (tests/unit/test_nn_normalizers.py, measured rollouts)


class LearnerService(ChunkService):
    name = "learner"
    grpc_service_name = LEARNER_SERVICE

    def __init__(
        self,
        cfg,
        ppo,
        settings: ServiceSettings,
        expected_actors: int,
        run_dir: str | Path | None = None,
        address: str | None = None,
        metrics_port: int | None = None,
        limits: InputLimits | None = None,
        callbacks: list | None = None,
    ):
        """cfg: TrainConfig; ppo: a constructed (or resumed) PPOLearner; callbacks: the run's
        trainer callbacks (`services.update.learners.RunLearners.callbacks`), run after every
        update as the trainers run them."""
        net = ppo.net_cfg
        limits = (limits or InputLimits()).validate()
        spec = service_chunk_spec(cfg, net.proprio_dim, net.action_dim, net.log_std, limits)
        store = WeightStore(settings.redis_url, "policy", prefix=settings.key_prefix, keep=settings.keep_versions)
        start = int(ppo.policy_version)
        super().__init__(
            settings,
            spec,
            store,
            address=address or settings.learner_address,
            metrics_port=settings.learner_metrics_port if metrics_port is None else metrics_port,
            expected_actors=expected_actors,
            max_policy_lag=cfg.max_policy_lag,
            accept_future=False,
            round_quorum=cfg.round_quorum,
            straggler_deadline_s=cfg.straggler_deadline_s,
            start_round=start,
            start_version=start,
            limits=limits,
            max_message_bytes=message_limit(cfg, net.proprio_dim, net.action_dim, limits, settings.max_message_bytes),
        )
        self.cfg = cfg
        if expected_actors >= LARGE_CLUSTER_ACTORS and (cfg.max_policy_lag == 0 or cfg.round_quorum == 1.0):
            log.warning(
                "learner: %d actors with max_policy_lag=%d and round_quorum=%g: every round waits for the "
                "slowest actor; large clusters run max_policy_lag=1 with round_quorum=0.95 "
                "(docs/services.md 'Large clusters')",
                expected_actors,
                cfg.max_policy_lag,
                cfg.round_quorum,
            )
        # The policy half of the learner component the trainers host (teamhoi.train.core):
        # the same update, callbacks and state; this service adds the transport.
        self.learning = PolicyLearning(ppo, callbacks)
        self.ppo = ppo
        self.callbacks = self.learning.callbacks
        self.run_dir = Path(run_dir) if run_dir is not None else None
        # Checkpoints are written off the update path, as the discriminator's are (issue 36):
        # the update pays for a detached copy of the state (~3x the policy's weights with
        # Adam's moments), not for torch.save + fsync.
        self.checkpoint_writer = CheckpointWriter("learner-checkpoint")
        self.rollout_names = MetricNames(limits.max_rollout_metrics)  # the actors' names, bounded over the run
        self.outlier_floors = outlier_floors(cfg, net.proprio_dim)
        self.outlier_chunks = 0
        # Sharded ingress (services.update.shard_ingress): the owner of every registered env
        # group. A learner group's followers take the chunks of theirs (their receipts enter
        # this service's assembler); a learner of one replica owns every group.
        self.ingress = getattr(ppo, "ingress", None)
        self.owners = OwnerMap(self.ingress.addresses if self.ingress is not None else [""])
        if self.ingress is not None:
            self.ingress.on_receipt = self._on_receipt

    # hooks ------------------------------------------------------------------------------------
    def decode(self, request):
        key, chunk, metrics, ends = decode_learner_chunk(request, self.spec, self.limits)
        # screened at the update, against the normaliser of that moment (screen_outliers)
        return key, Submitted(chunk, metrics, ends, outlier=None), chunk.num_agent_steps

    def _on_receipt(self, held: HeldChunk, extra: dict) -> None:
        """A follower took a chunk of a group it owns (LeaderIngress): into the round as if
        it had come here, with the checks a Submit makes of its sender."""
        key = held.key
        with self._lock:
            registered_n = self._actor_groups.get(key.actor_id, {}).get(key.env_group)
        if not self.assembler.is_registered(key.actor_id) or registered_n != held.team_size:
            self._count("unregistered")
            return
        item = Submitted(held, extra["metrics"], extra["ends"], outlier=extra["outlier"])
        self._count(self.assembler.offer(key, (item, held.num_agent_steps)))

    @property
    def shard_map_version(self) -> int:
        return self.owners.version

    def modules_to_check(self):
        return {"model": self.ppo.model}

    def snapshot(self):
        return self.learning.snapshot()

    def restore(self, snap) -> None:
        self.learning.restore(snap)
        # The version advances anyway: actors wait for it; it carries the previous weights.
        self.ppo.policy_version = int(snap["learner"]["policy_version"]) + 1

    def trained_learner(self):
        return self.ppo

    def screen_outliers(self, batch):
        """The batch without the chunks whose observations are outliers of the normaliser's
        statistics (module docstring); returns (batch, dropped keys)."""
        norm = self.ppo.model.obs_normalizer
        keep, dropped = [], []
        for item, key in zip(batch.items, batch.keys):
            sub = item[0]
            # a follower's chunk was screened where it arrived, with the same normaliser
            worst = sub.outlier if sub.outlier is not None else worst_outlier(norm, self.outlier_floors, sub.chunk)
            if worst[1] > OUTLIER_Z:
                dropped.append(key)
                log.warning(
                    "learner: dropped chunk %s/%s v%d seq %d from update %d: its %s observations stray %.3g "
                    "floored standard deviations from the normaliser's (> %g)",
                    key.actor_id,
                    key.env_group,
                    key.policy_version,
                    key.sequence,
                    self.version + 1,
                    worst[0],
                    worst[1],
                    OUTLIER_Z,
                )
            else:
                keep.append((item, key))
        if not dropped:
            return batch, dropped
        self.outlier_chunks += len(dropped)
        self.metrics.outlier_chunks.inc(len(dropped))
        return dataclasses.replace(batch, items=[i for i, _ in keep], keys=[k for _, k in keep]), dropped

    def update(self, batch) -> dict[str, float]:
        batch, dropped = self.screen_outliers(batch)
        if not batch.items:  # every chunk an outlier: no update; the version advances with the same weights
            self.ppo.policy_version = self.version + 1
            return {
                "service/outlier_chunks": float(len(dropped)),
                "service/chunks": 0.0,
                "service/round": float(batch.round),
            }
        chunks = [sub.chunk for sub, _ in batch.items]
        # the schedules' progress = updates done / iterations, as in the trainers
        # (teamhoi.train.core.TrainerCore.run_progress)
        stats, flat = self.learning.update(chunks, self.version / max(1, self.cfg.iterations))
        if int(self.ppo.policy_version) != self.version + 1:
            raise RuntimeError(
                f"PPOLearner.policy_version {self.ppo.policy_version} != service version "
                f"{self.version} + 1 after an update"
            )
        self.count_samples(batch)
        for n, count in stats.samples_per_team_size.items():
            self.metrics.samples_by_team_size.labels(str(n)).inc(count)
        flat["service/chunks"] = float(len(chunks))
        flat["service/outlier_chunks"] = float(len(dropped))
        flat["service/round"] = float(batch.round)
        flat["service/timed_out_actors"] = float(len(batch.timed_out_actors))
        lags = [batch.round - k.policy_version for k in batch.keys]  # 0 = on-policy (max_policy_lag 0)
        flat["service/policy_lag_mean"] = float(sum(lags) / len(lags))
        flat["service/policy_lag_max"] = float(max(lags))
        rollout = [sub.rollout_metrics for sub, _ in batch.items]
        kept, dropped = self.rollout_names.admit([m for m in rollout if m])
        if dropped:
            self.metrics.dropped_rollout_metrics.inc(dropped)
        flat.update(merge_rollout_metrics([m for m in kept if m]))
        episode_ends = episode_ends_of_batch(
            (sub.chunk.team_size, sub.chunk.table, sub.episode_ends) for sub, _ in batch.items
        )
        flat.update(self.learning.after_update(self.version + 1, episode_ends))
        log.info(
            "learner: update %d from %d chunks, %d samples (%.2f s)",
            self.version + 1,
            len(chunks),
            stats.samples,
            stats.update_seconds,
        )
        return flat

    def weights(self) -> dict[str, Any]:
        return cast_for_inference(self.ppo.inference_state_dict(), self.settings.inference_dtype)

    def checkpoint(self, updates: int, force: bool = False) -> bool:
        every = self.cfg.checkpoint_interval
        it = updates
        if self.run_dir is None or not (
            force or it >= self.cfg.iterations or (every and it % every == 0) or self.checkpoint_due_by_time()
        ):
            return False
        self.checkpoint_writer.submit(
            self.run_dir,
            it,
            checkpoint_state(
                "policy",
                self.cfg.to_dict(),
                {**vars(self.counters), "updates": it},
                self.learning.snapshot(),  # owns its tensors: the next update does not change it
            ),
            keep=self.cfg.keep_checkpoints,
            kind="policy",
        )
        return True

    def finish_checkpoints(self) -> None:
        self.checkpoint_writer.flush()

    def register_reply(self, request: service_pb2.RegisterRequest) -> service_pb2.RegisterReply:
        before = self.owners.version
        addresses, version = self.owners.register(
            request.actor_id,
            [(g.env_group, int(g.team_size), int(g.team_size) * max(1, g.num_envs)) for g in request.groups],
        )
        if self.ingress is not None and version != before:
            self.ingress.publish(self.owners.follower_tables())  # before the reply: the actor's chunks follow
        return service_pb2.RegisterReply(
            policy_version=self.version,
            max_policy_lag=self.cfg.max_policy_lag,
            shard_addresses=addresses,
            shard_map_version=version,
        )

    def add_servicer(self, server: grpc.Server) -> None:
        add_unary_service(
            server,
            service_pb2.DESCRIPTOR,
            "Learner",
            {"Register": self.rpc_register, "SubmitChunk": self.rpc_submit, "Status": self.rpc_status},
        )


def merge_rollout_metrics(per_actor: list[dict[str, float]]) -> dict[str, float]:
    """Actors' collect() metrics of one iteration -> one set, weighted by agent steps.

    Per-agent-step means (reward terms) combine exactly this way; per-episode figures
    (returns, success) are approximated by the same weights. 'agent_steps' is summed."""
    if not per_actor:
        return {}
    weights = [max(float(m.get("agent_steps", 1.0)), 1.0) for m in per_actor]
    keys = sorted({k for m in per_actor for k in m if k != "agent_steps"})
    out = {}
    for k in keys:
        pairs = [(w, m[k]) for w, m in zip(weights, per_actor) if k in m]
        out[k] = sum(w * v for w, v in pairs) / sum(w for w, _ in pairs)
    out["rollout/agent_steps"] = float(sum(m.get("agent_steps", 0.0) for m in per_actor))
    return out
