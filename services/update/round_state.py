"""The round a service assembles (services.update.assembler.RoundState) on the wire: Status
with include_round (the launcher's stall report, `teamhoi status`)."""

from __future__ import annotations

from services.update.assembler import ActorOwing, RoundState
from services.wire.proto import service_pb2


def round_state_to_proto(state: RoundState) -> service_pb2.RoundState:
    return service_pb2.RoundState(
        round=state.round,
        expected_actors=state.expected_actors,
        counted=state.counted,
        oldest_wait_s=state.oldest_wait_s,
        actor_timeout_s=state.actor_timeout_s,
        actors=[
            service_pb2.ActorOwing(
                actor_id=a.actor_id, counted=a.counted, owed_groups=list(a.owed_groups), buffered=a.buffered
            )
            for a in state.actors
        ],
    )


def round_state_from_proto(msg: service_pb2.RoundState) -> RoundState:
    return RoundState(
        round=int(msg.round),
        expected_actors=int(msg.expected_actors),
        counted=int(msg.counted),
        oldest_wait_s=float(msg.oldest_wait_s),
        actor_timeout_s=float(msg.actor_timeout_s),
        actors=tuple(
            ActorOwing(actor_id=a.actor_id, counted=a.counted, owed_groups=tuple(a.owed_groups), buffered=a.buffered)
            for a in msg.actors
        ),
    )
