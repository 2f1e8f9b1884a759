"""Assembling one update's batch from chunks streamed by many actors (docs/services.md).

Shared by the learner (PPO batch) and the discriminator (AMP window batch). Pure logic, no
sockets, so it is unit-tested alone; the gRPC servicers call it under their own threads.

Rounds. Every chunk carries the policy version that produced it; the assembler builds the
batch of `current` = the round it is assembling (for the learner, the newest published
policy version). A chunk of round r is

- STALE when current - r > max_policy_lag (dropped, counted);
- in the FUTURE when r > current: the learner refuses it (no actor can have weights that
  were not published yet); the discriminator, which may run behind the learner, buffers it
  for its round;
- AHEAD (not buffered; the sender waits and sends it again) when it is more than
  `max_future_rounds` ahead of the round being assembled: back-pressure of a discriminator
  that is slower than the learner, never an error that ends an actor's loop;
- OVERFLOW (refused, RESOURCE_EXHAUSTED) when its (actor, env group) already has
  `max_buffered_per_group` chunks buffered: an honest actor sends one chunk per group and
  round, so whatever a client sends, the buffer holds at most that many per registered group;
- a DUPLICATE when its key (actor id, env group, policy version, sequence) was accepted
  before (a restarted actor re-sending what its previous incarnation sent);
- otherwise ACCEPTED.

Readiness. One update consumes one iteration of every counted actor: the batch is ready when
every (actor, env group) of a counted actor has at least one buffered chunk of round <=
current and, before the first update, at least `expected_actors` actors are counted (so the
first update does not start with whichever actor came first). An actor is counted once it is
registered and one of its chunks has arrived (accepted, duplicate or stale; an id that
delivered before is counted again as soon as it registers again, so a restarted actor is
awaited in the next round). A registration alone costs nothing: a caller that registers and
never sends is awaited by no round (docs/reliability.md "No single caller stalls a run"), and
when the registration table is full the oldest such idle registration makes room
(`evict_idle`). Later rounds expect exactly the counted set, so an actor lost for good costs
one deadline, not one per round. Each update takes at most one chunk per (actor, env group),
the oldest; an actor running ahead (max_policy_lag > 0) keeps the rest buffered for the next
updates.

Stragglers (issue 36). With `round_quorum` q < 1 a round closes once all but (1 - q) of the
counted (actor, env group) pairs have a chunk, and with `straggler_deadline_s` > 0 once the
oldest eligible chunk has waited that long, whichever comes first; the actors it did not
wait for stay registered and counted (they are slow, not gone): with max_policy_lag >= 1
their late chunk is taken by the next round (the decoupled objective weighs it), with lag 0
it is STALE. A straggler that still owes a round actor_timeout_s after it first did is
deregistered as at the deadline below. q = 1 and no deadline: every round waits for all.

Every round is bounded whatever any caller does: when the oldest buffered chunk of the round
has waited `actor_timeout_s`, counted actors that still owe a chunk are deregistered
(counted; a restarted actor registers again) and the batch goes ahead with the chunks
present; a round of the discriminator for which no chunk arrived at all (every actor skipped
it) is skipped once the oldest chunk of a later round has waited `actor_timeout_s`
(`skipped_rounds_total`), so actors held back by AHEAD are never held for ever.

Cost (issue 36). A chunk costs O(1) here, whatever the number of actors or of buffered
chunks: readiness is a count of the (actor, env group) pairs of counted actors that owe a
chunk of the round (`_owed`, kept up to date by every offer, registration and
deregistration), plus the arrival time of the oldest eligible chunk; the O(buffered +
registered) work (sorting the batch, re-counting for the next round) happens once per
round, in `take`.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from services.wire.codec import ChunkKey

T = TypeVar("T")

ACCEPTED, DUPLICATE, STALE, FUTURE, AHEAD, OVERFLOW = "accepted", "duplicate", "stale", "future", "ahead", "overflow"
# Outcomes that show the sender is a live actor of this run (it is then counted for rounds).
_DELIVERED = (ACCEPTED, DUPLICATE, STALE)


@dataclass
class _Registration:
    actor_id: str
    incarnation: int
    groups: tuple[str, ...]
    time: float


@dataclass
class Batch(Generic[T]):
    round: int  # the round this batch completes
    items: list[T]
    keys: list[ChunkKey]
    wait_s: float  # first buffered chunk -> ready
    timed_out_actors: list[str] = field(default_factory=list)
    dropped_stale: int = 0  # buffered chunks that fell out of the lag window at this take
    stragglers: int = 0  # counted actors the straggler cut-off did not wait for (still registered)


@dataclass(frozen=True)
class ActorOwing:
    """One registered actor in the round being assembled (`BatchAssembler.round_state`)."""

    actor_id: str
    counted: bool  # it delivered: rounds wait for it (a registration alone is awaited by none)
    owed_groups: tuple[str, ...]  # its env groups without a chunk of the round (<= current)
    buffered: int  # its chunks buffered, any round


# At most this many actors named in one line (a stalled round at thousands of actors).
NAMED_ACTORS = 12

# `expected_actors` of a service that does not know yet how many actors the run has (a
# cluster service, restarted or not, before the launcher publishes the count: services.run.serve):
# no first update can start until it does.
UNKNOWN_ACTORS = 1 << 30


@dataclass(frozen=True)
class RoundState:
    """What the round being assembled waits for: built only on request (Status with
    include_round, the launcher's report when no update came for a while), never per chunk."""

    round: int
    expected_actors: int  # counted actors the first update still waits for (0 after it)
    counted: int
    oldest_wait_s: float  # since the oldest chunk of the round arrived; -1: none arrived yet
    actor_timeout_s: float
    actors: tuple[ActorOwing, ...]

    def waits_for(self) -> list[ActorOwing]:
        """Counted actors that owe the round a chunk."""
        return [a for a in self.actors if a.counted and a.owed_groups]

    def describe(self) -> str:
        """One line: the round, whom it waits for (owed groups), the registrations it does not
        wait for, and how long the oldest chunk has waited against the actor deadline."""
        owing = self.waits_for()
        named = ", ".join(
            f"{a.actor_id} (owes {', '.join(a.owed_groups)}; buffered {a.buffered})" for a in owing[:NAMED_ACTORS]
        )
        if len(owing) > NAMED_ACTORS:
            named += f", +{len(owing) - NAMED_ACTORS} more"
        if owing:
            text = f"round {self.round} waits for {len(owing)} of {self.counted} counted actors: {named}"
        elif self.expected_actors >= UNKNOWN_ACTORS:
            text = (
                f"round {self.round} waits for the launcher's count of actors before its first update "
                f"({self.counted} counted so far)"
            )
        elif self.expected_actors > self.counted:
            text = f"round {self.round} waits for {self.expected_actors - self.counted} more actors to deliver (first update)"
        else:
            text = f"round {self.round} owes nothing: it closes at the next check"
        idle = [a.actor_id for a in self.actors if not a.counted]
        if idle:
            more = f", +{len(idle) - NAMED_ACTORS} more" if len(idle) > NAMED_ACTORS else ""
            text += f"; registered, not delivered (not awaited): {', '.join(idle[:NAMED_ACTORS])}{more}"
        if self.oldest_wait_s < 0:
            text += "; no chunk of the round has arrived (the actor deadline starts with the first)"
        else:
            text += f"; its oldest chunk waited {self.oldest_wait_s:.0f} s of actor_timeout_s {self.actor_timeout_s:g}"
        return text


class BatchAssembler(Generic[T]):
    def __init__(
        self,
        max_policy_lag: int = 0,
        expected_actors: int = 1,
        actor_timeout_s: float = 60.0,
        accept_future: bool = False,
        start_round: int = 0,
        max_future_rounds: int = 8,
        max_buffered_per_group: int | None = None,
        remember_delivered: int = 4096,
        round_quorum: float = 1.0,
        straggler_deadline_s: float = 0.0,
    ):
        if max_policy_lag < 0:
            raise ValueError(f"max_policy_lag must be >= 0, got {max_policy_lag}")
        if expected_actors < 1:
            raise ValueError(f"expected_actors must be >= 1, got {expected_actors}")
        if actor_timeout_s <= 0:
            raise ValueError(f"actor_timeout_s must be > 0, got {actor_timeout_s}")
        if not 0.0 < round_quorum <= 1.0:
            raise ValueError(f"round_quorum: {round_quorum} is out of range; allowed range (0, 1]")
        if straggler_deadline_s < 0:
            raise ValueError(f"straggler_deadline_s: {straggler_deadline_s} is out of range; allowed range [0, inf)")
        self.round_quorum = float(round_quorum)
        self.straggler_deadline_s = float(straggler_deadline_s)
        self.max_policy_lag = int(max_policy_lag)
        self.expected_actors = int(expected_actors)
        self.actor_timeout_s = float(actor_timeout_s)
        self.accept_future = accept_future
        self.max_future_rounds = int(max_future_rounds) if accept_future else 0
        # One chunk per round in the lag window (+ the future rounds a lagging discriminator
        # buffers): more from one (actor, group) can only be a client bug or an attack.
        self.max_buffered_per_group = (
            int(max_buffered_per_group)
            if max_buffered_per_group is not None
            else self.max_policy_lag + 1 + self.max_future_rounds
        )
        if self.max_buffered_per_group < 1:
            raise ValueError(f"max_buffered_per_group must be >= 1, got {self.max_buffered_per_group}")
        self._per_group: dict[tuple[str, str], int] = {}
        self.current = int(start_round)
        self._registered: dict[str, _Registration] = {}
        self._buffer: list[tuple[ChunkKey, T, float]] = []
        self._seen: set[ChunkKey] = set()
        self._group_order: dict[tuple[str, str], int] = {}
        # Ids whose chunks have arrived (insertion order = first delivery), kept after a
        # deadline deregistration so that the restarted actor is awaited at once; at most
        # `remember_delivered` (the oldest ids not registered now are forgotten first).
        self._delivered: dict[str, None] = {}
        self.remember_delivered = int(remember_delivered)
        self.timed_out_total = 0
        self.skipped_rounds_total = 0
        self.evicted_total = 0
        self.batches_taken = 0
        # O(1) readiness (module docstring "Cost"): eligible buffered chunks per (actor,
        # group); the registered (actor, group) pairs of counted actors without one; counted
        # actors; arrival of the oldest eligible chunk and of the oldest buffered one.
        self._have: dict[tuple[str, str], int] = {}
        self._owed = 0
        self._pairs = 0  # registered (actor, group) pairs of counted actors: what a round owes in all
        self._n_counted = 0
        # Stragglers the cut-off went ahead without: when each first owed a round. One still
        # owing actor_timeout_s later is deregistered as at a deadline (a dead actor does not
        # hold a share of the quorum for ever).
        self._owing_since: dict[str, float] = {}
        self._first_eligible: float | None = None
        self._first_buffered: float | None = None
        self.lock = threading.Condition()

    # registration ---------------------------------------------------------------------------
    def register(self, actor_id: str, incarnation: int, groups: list[str], now: float | None = None) -> None:
        if not actor_id or not groups:
            raise ValueError(f"register: actor_id and groups must be non-empty (got {actor_id!r}, {groups!r})")
        with self.lock:
            t = time.monotonic() if now is None else now
            old = self._registered.get(actor_id)
            if old is not None:  # a re-registration replaces the group list: forget the old order
                self._uncount(actor_id)
                for g in old.groups:
                    self._group_order.pop((actor_id, g), None)
            self._registered[actor_id] = _Registration(actor_id, int(incarnation), tuple(groups), t)
            for i, g in enumerate(groups):
                self._group_order[(actor_id, g)] = i
            self._count_in(actor_id)
            self.lock.notify_all()

    # the O(1) readiness counts ----------------------------------------------------------------
    def _owed_by(self, actor_id: str) -> int:
        reg = self._registered[actor_id]
        return sum(1 for g in reg.groups if not self._have.get((actor_id, g)))

    def _count_in(self, actor_id: str) -> None:
        """`actor_id` (registered) is counted now if it has delivered: add what it owes."""
        if actor_id in self._registered and actor_id in self._delivered:
            self._n_counted += 1
            self._owed += self._owed_by(actor_id)
            self._pairs += len(self._registered[actor_id].groups)

    def _uncount(self, actor_id: str) -> None:
        """Before `actor_id`'s registration changes or goes: take out what it owed."""
        if actor_id in self._registered and actor_id in self._delivered:
            self._n_counted -= 1
            self._owed -= self._owed_by(actor_id)
            self._pairs -= len(self._registered[actor_id].groups)

    def _recount(self) -> None:
        """Everything the counts hold, from the buffer and the tables (once per round)."""
        self._have = {}
        self._first_eligible = self._first_buffered = None
        for k, _, t in self._buffer:
            if self._first_buffered is None or t < self._first_buffered:
                self._first_buffered = t
            if k.policy_version <= self.current:
                g = (k.actor_id, k.env_group)
                self._have[g] = self._have.get(g, 0) + 1
                if self._first_eligible is None or t < self._first_eligible:
                    self._first_eligible = t
        counted = [a for a in self._registered if a in self._delivered]
        self._n_counted = len(counted)
        self._owed = sum(self._owed_by(a) for a in counted)
        self._pairs = sum(len(self._registered[a].groups) for a in counted)

    def is_registered(self, actor_id: str) -> bool:
        with self.lock:
            return actor_id in self._registered

    def is_counted(self, actor_id: str) -> bool:
        """Registered and delivered: rounds wait for this actor."""
        with self.lock:
            return actor_id in self._registered and actor_id in self._delivered

    def evict_idle(self) -> str | None:
        """Deregister the oldest registration whose actor never delivered a chunk (it is
        awaited by no round; a real actor that is evicted before its first chunk is answered
        FAILED_PRECONDITION and registers again). Returns its id, or None when every
        registered actor has delivered."""
        with self.lock:
            victim = None  # O(registered), only when the registration table is full
            for r in self._registered.values():
                if r.actor_id not in self._delivered and (victim is None or r.time < victim.time):
                    victim = r
            if victim is None:
                return None
            victim = victim.actor_id
            self._deregister(victim)
            self.evicted_total += 1
            self.lock.notify_all()
            return victim

    def _deregister(self, actor_id: str) -> None:
        self._uncount(actor_id)
        reg = self._registered.pop(actor_id)
        for g in reg.groups:
            self._group_order.pop((actor_id, g), None)

    def _mark_delivered(self, actor_id: str) -> None:
        if actor_id not in self._registered or actor_id in self._delivered:
            return
        self._delivered[actor_id] = None
        self._count_in(actor_id)
        if len(self._delivered) > self.remember_delivered:
            for old in [a for a in self._delivered if a not in self._registered]:
                if len(self._delivered) <= self.remember_delivered:
                    break
                del self._delivered[old]

    @property
    def counted_actors(self) -> int:
        with self.lock:
            return self._n_counted

    @property
    def registered_actors(self) -> int:
        with self.lock:
            return len(self._registered)

    @property
    def buffered(self) -> int:
        with self.lock:
            return len(self._buffer)

    # intake ---------------------------------------------------------------------------------
    def offer(self, key: ChunkKey, item: T, now: float | None = None) -> str:
        """Classify one chunk and buffer it when ACCEPTED (see module docstring)."""
        with self.lock:
            outcome = self._classify(key)
            if outcome in _DELIVERED:
                self._mark_delivered(key.actor_id)
            if outcome != ACCEPTED:
                return outcome
            group = (key.actor_id, key.env_group)
            self._seen.add(key)
            self._per_group[group] = self._per_group.get(group, 0) + 1
            t = time.monotonic() if now is None else now
            self._buffer.append((key, item, t))
            if self._first_buffered is None or t < self._first_buffered:
                self._first_buffered = t
            if key.policy_version <= self.current:  # eligible for the round being assembled
                have = self._have.get(group, 0)
                self._have[group] = have + 1
                if not have and group in self._group_order and key.actor_id in self._delivered:
                    self._owed -= 1  # a registered group of a counted actor: it owes no more
                if self._first_eligible is None or t < self._first_eligible:
                    self._first_eligible = t
            self.lock.notify_all()
            return ACCEPTED

    def _classify(self, key: ChunkKey) -> str:
        r = key.policy_version
        if self.current - r > self.max_policy_lag:
            return STALE
        if r > self.current and not self.accept_future:
            return FUTURE
        if key in self._seen:
            return DUPLICATE
        if r - self.current > self.max_future_rounds:
            return AHEAD
        if self._per_group.get((key.actor_id, key.env_group), 0) >= self.max_buffered_per_group:
            return OVERFLOW
        return ACCEPTED

    def is_ahead(self, policy_version: int) -> bool:
        """A chunk of this version would be AHEAD (checked before it is decoded)."""
        with self.lock:
            return self.accept_future and policy_version - self.current > self.max_future_rounds

    # batching -------------------------------------------------------------------------------
    def _eligible(self) -> list[tuple[ChunkKey, T, float]]:
        return [b for b in self._buffer if b[0].policy_version <= self.current]

    def _enough_actors(self) -> bool:
        return self.batches_taken > 0 or self._n_counted >= self.expected_actors

    def _missing(self) -> list[str]:
        """Counted actors with a group that has no eligible chunk (registered-only ones are not
        awaited: a registration alone must not hold a round). O(registered): at a take only."""
        return [
            reg.actor_id
            for reg in self._registered.values()
            if reg.actor_id in self._delivered and any(not self._have.get((reg.actor_id, g)) for g in reg.groups)
        ]

    def _skip_empty_rounds(self, now: float) -> None:
        """Discriminator: no chunk of the current round can come any more when every buffered
        chunk is of a later round and the oldest has waited actor_timeout_s; move to it."""
        if not self.accept_future or self._first_buffered is None or self._first_eligible is not None:
            return
        if now - self._first_buffered < self.actor_timeout_s:
            return
        first = min(k.policy_version for k, _, _ in self._buffer)
        self.skipped_rounds_total += first - self.current
        self.current = first
        self._recount()

    def ready(self, now: float | None = None) -> bool:
        with self.lock:
            now = time.monotonic() if now is None else now
            self._skip_empty_rounds(now)
            if self._first_eligible is None:
                return False
            return self._cut_off(now) or now - self._first_eligible >= self.actor_timeout_s

    def _cut_off(self, now: float) -> bool:
        """The round may close with the chunks present (module docstring "Stragglers"): every
        counted (actor, group) delivered, or all but (1 - round_quorum) of them, or the oldest
        eligible chunk has waited straggler_deadline_s (> 0). O(1)."""
        if not self._enough_actors() or self._first_eligible is None:
            return False
        if self._owed <= math.floor((1.0 - self.round_quorum) * self._pairs + 1e-9):
            return True
        return self.straggler_deadline_s > 0 and now - self._first_eligible >= self.straggler_deadline_s

    def take(self, now: float | None = None) -> Batch[T]:
        """Remove and return the ready batch, deregistering actors that missed the deadline,
        and move on to the next round. Call only when ready()."""
        with self.lock:
            now = time.monotonic() if now is None else now
            eligible = self._eligible()
            if not eligible:
                raise RuntimeError("take() called with no eligible chunks; check ready() first")
            timed_out: list[str] = []
            missing: list[str] = []
            complete = self._owed == 0 and self._enough_actors()
            if not complete:
                missing = self._missing()
                if self._cut_off(now):  # stragglers stay registered, unless late for actor_timeout_s
                    start = self._first_eligible if self._first_eligible is not None else now
                    for a in missing:
                        self._owing_since.setdefault(a, start)
                    timed_out = [a for a in missing if now - self._owing_since[a] >= self.actor_timeout_s]
                else:  # the actor deadline: whoever owes a chunk is deregistered
                    timed_out = missing
                for a in timed_out:
                    self._deregister(a)
                self.timed_out_total += len(timed_out)
            late = set(missing) - set(timed_out)
            self._owing_since = {a: t for a, t in self._owing_since.items() if a in late}
            eligible.sort(
                key=lambda b: (
                    b[0].actor_id,
                    self._group_order.get((b[0].actor_id, b[0].env_group), 0),
                    b[0].policy_version,
                    b[0].sequence,
                )
            )
            # One chunk per (actor, group) per update: an actor running ahead (max_policy_lag
            # > 0) keeps its newer chunks for the next updates, so every update is one
            # iteration of every actor.
            chosen, seen_groups = [], set()
            for b in eligible:
                g = (b[0].actor_id, b[0].env_group)
                if g not in seen_groups:
                    seen_groups.add(g)
                    chosen.append(b)
            chosen_ids = {id(b) for b in chosen}
            batch = Batch(
                round=self.current,
                items=[b[1] for b in chosen],
                keys=[b[0] for b in chosen],
                wait_s=now - min(b[2] for b in chosen),
                timed_out_actors=timed_out,
                stragglers=len(late),
            )
            self.current += 1
            self.batches_taken += 1
            # What stays buffered must still be within the lag of the next round.
            floor = self.current - self.max_policy_lag
            rest = [b for b in self._buffer if id(b) not in chosen_ids]
            self._buffer = [b for b in rest if b[0].policy_version >= floor]
            batch.dropped_stale = len(rest) - len(self._buffer)
            self._per_group = {}
            for b in self._buffer:
                g = (b[0].actor_id, b[0].env_group)
                self._per_group[g] = self._per_group.get(g, 0) + 1
            # Keys of rounds that can no longer be accepted need not be remembered.
            self._seen = {k for k in self._seen if k.policy_version >= floor}
            self._recount()
            return batch

    def wait_ready(self, timeout_s: float, stop: threading.Event | None = None) -> bool:
        """Block until ready() (re-checked at least every 0.5 s for the timeout path)."""
        deadline = time.monotonic() + timeout_s
        with self.lock:
            while not self.ready():
                if stop is not None and stop.is_set():
                    return False
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self.lock.wait(timeout=min(0.5, remaining))
            return True

    def registered_groups(self) -> list[str]:
        """ "<actor id>/<env group>" of every registered actor's groups (the operator's view)."""
        with self.lock:
            return [f"{a}/{g}" for a, reg in sorted(self._registered.items()) for g in reg.groups]

    def round_state(self, now: float | None = None) -> RoundState:
        """The round being assembled, per registered actor (O(registered + buffered): on
        request only, see RoundState)."""
        with self.lock:
            now = time.monotonic() if now is None else now
            buffered: dict[str, int] = {}
            for k, _, _ in self._buffer:
                buffered[k.actor_id] = buffered.get(k.actor_id, 0) + 1
            actors = tuple(
                ActorOwing(
                    actor_id=a,
                    counted=a in self._delivered,
                    owed_groups=tuple(g for g in reg.groups if not self._have.get((a, g))),
                    buffered=buffered.get(a, 0),
                )
                for a, reg in sorted(self._registered.items())
            )
            return RoundState(
                round=self.current,
                expected_actors=0 if self.batches_taken else self.expected_actors,
                counted=self._n_counted,
                oldest_wait_s=-1.0 if self._first_eligible is None else now - self._first_eligible,
                actor_timeout_s=self.actor_timeout_s,
                actors=actors,
            )

    def snapshot(self) -> dict[str, Any]:
        with self.lock:
            return {
                "current": self.current,
                "registered": sorted(self._registered),
                "counted": sorted(a for a in self._registered if a in self._delivered),
                "groups": {a: list(reg.groups) for a, reg in sorted(self._registered.items())},
                "buffered": len(self._buffer),
                "timed_out_total": self.timed_out_total,
                "skipped_rounds_total": self.skipped_rounds_total,
                "evicted_total": self.evicted_total,
            }
