"""The discriminator service: gRPC `teamhoi.v1.Discriminator` around
`teamhoi.rl.amp.DiscriminatorLearner` (spec 6).

It owns the reference motion datasets (the learner loads them from `amp.far_motions` /
`amp.near_motions`), receives the agent AMP windows of every chunk as `AmpWindowBatch`es,
trains D_full (on windows whose 5 frames are all far from the table) and D_masked (all
windows, arm-masked) once per policy iteration, and publishes the `DiscriminatorPair`
weights to Redis as version w+1.

Batches are keyed by the policy version of the windows, like the learner's, but this
service may run behind the learner (actors do not wait for it): windows of a newer policy
version are buffered for their round instead of refused. Actors use whatever discriminator
version they last fetched (bounded staleness, stamped on every chunk).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import grpc

from services.update.chunk_service import ChunkService
from services.weights.weight_store import WeightStore, cast_for_inference
from services.wire.codec import proto_to_amp
from services.wire.grpc_util import DISCRIMINATOR_SERVICE, add_unary_service
from services.wire.limits import InputLimits, message_limit, service_chunk_spec
from services.wire.proto import service_pb2
from services.wire.settings import ServiceSettings
from teamhoi.rl.amp import BUFFERS
from teamhoi.train.buffer_segments import BufferSegments
from teamhoi.train.checkpoint import CheckpointWriter, checkpoint_state
from teamhoi.train.core import DiscriminatorLearning

log = logging.getLogger(__name__)


class DiscriminatorService(ChunkService):
    name = "discriminator"
    grpc_service_name = DISCRIMINATOR_SERVICE

    def __init__(
        self,
        cfg,
        disc,
        settings: ServiceSettings,
        expected_actors: int,
        proprio_dim: int,
        action_dim: int,
        start_round: int = 0,
        run_dir: str | Path | None = None,
        address: str | None = None,
        metrics_port: int | None = None,
        limits: InputLimits | None = None,
    ):
        """cfg: TrainConfig; disc: a constructed (or resumed) DiscriminatorLearner;
        start_round: the policy version whose windows come first (0, or the resumed learner's)."""
        limits = (limits or InputLimits()).validate()
        spec = service_chunk_spec(cfg, proprio_dim, action_dim, cfg.network.log_std, limits)
        store = WeightStore(
            settings.redis_url, "discriminator", prefix=settings.key_prefix, keep=settings.keep_versions
        )
        super().__init__(
            settings,
            spec,
            store,
            address=address or settings.discriminator_address,
            metrics_port=settings.discriminator_metrics_port if metrics_port is None else metrics_port,
            expected_actors=expected_actors,
            max_policy_lag=cfg.max_policy_lag,
            accept_future=True,
            round_quorum=cfg.round_quorum,
            straggler_deadline_s=cfg.straggler_deadline_s,
            start_round=start_round,
            start_version=int(disc.discriminator_version),
            limits=limits,
            max_message_bytes=message_limit(cfg, proprio_dim, action_dim, limits, settings.max_message_bytes),
        )
        self.cfg = cfg
        # The discriminator half of the learner component the trainers host
        # (teamhoi.train.core): the same update and state; this service adds the transport.
        self.learning = DiscriminatorLearning(disc)
        self.disc = disc
        self.run_dir = Path(run_dir) if run_dir is not None else None
        # Checkpoints leave the update loop as a snapshot (the learner's state owns its
        # tensors) and are written on this thread (issue 36: the buffers made each one ~2 GB).
        self.checkpoint_writer = CheckpointWriter("discriminator-checkpoint")
        # The replay and demo buffers as segment files, each written once: a checkpoint
        # copies and writes only the segments changed since the last one on disk.
        self.buffer_segments = BufferSegments()

    def decode(self, request):
        w = proto_to_amp(request, self.spec)
        return w.key, w, w.num_samples

    def update(self, batch) -> dict[str, float]:
        # The windows of each chunk, as the trainers update from their chunks' (spec 6:
        # D_full trains only on windows whose 5 frames are all far from the table).
        windows = [w for w, _ in batch.items]
        stats, flat = self.learning.update(windows)
        if int(self.disc.discriminator_version) != self.version + 1:
            raise RuntimeError(
                f"DiscriminatorLearner.discriminator_version {self.disc.discriminator_version} != "
                f"service version {self.version} + 1 after an update"
            )
        self.count_samples(batch)
        flat["service/chunks"] = float(len(batch.items))
        flat["service/round"] = float(batch.round)
        log.info(
            "discriminator: update %d from %d windows (policy round %d)",
            self.version + 1,
            int(stats.samples_masked),
            batch.round,
        )
        return flat

    def weights(self) -> dict[str, Any]:
        return cast_for_inference(self.disc.inference_state_dict(), self.settings.inference_dtype)

    def modules_to_check(self):
        return {"discriminators": self.disc.model}

    def snapshot(self):
        return self.learning.snapshot()

    def restore(self, snap) -> None:
        self.learning.restore(snap)
        self.disc.discriminator_version = int(snap["discriminators"]["discriminator_version"]) + 1

    def trained_learner(self):
        return self.disc

    def checkpoint(self, updates: int, force: bool = False) -> bool:
        every = self.cfg.checkpoint_interval
        it = updates
        # The last round of the run is policy version iterations - 1 (after a resume this
        # service's own update count can be a round behind the learner's).
        last_round = self.assembler.current >= self.cfg.iterations
        if self.run_dir is None or not (
            force or last_round or (every and it % every == 0) or self.checkpoint_due_by_time()
        ):
            return False

        parts = self.learning.state_dict(include_buffers=False)
        entries, files = self.buffer_segments.snapshot({name: getattr(self.disc, name) for name in BUFFERS}, it)
        parts["discriminators"].pop("buffers")
        parts["discriminators"].update(entries)
        self.checkpoint_writer.submit(
            self.run_dir,
            it,
            checkpoint_state(
                "discriminator",
                self.cfg.to_dict(),
                {**vars(self.counters), "updates": it, "round": self.assembler.current},
                parts,
            ),
            keep=self.cfg.keep_checkpoints,
            kind="discriminator",
            segment_files=files,
            written=lambda: self.buffer_segments.committed(entries),
        )
        return True

    def finish_checkpoints(self) -> None:
        self.checkpoint_writer.flush()

    def register_reply(self, request: service_pb2.RegisterRequest) -> service_pb2.RegisterReply:
        return service_pb2.RegisterReply(discriminator_version=self.version, max_policy_lag=self.cfg.max_policy_lag)

    def add_servicer(self, server: grpc.Server) -> None:
        add_unary_service(
            server,
            service_pb2.DESCRIPTOR,
            "Discriminator",
            {"Register": self.rpc_register, "SubmitWindows": self.rpc_submit, "Status": self.rpc_status},
        )
