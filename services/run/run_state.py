"""What the processes of one cluster run tell each other through Redis (key prefix
`ServiceSettings.key_prefix`): the actor count the launcher chose and that the run is over.

- `<prefix>:run:num_actors`: written by `teamhoi train --cluster` before it starts the
  actors, when $TEAMHOI_NUM_ACTORS is empty and the count comes from the Ray cluster's CPUs.
  The learner and discriminator (`python -m services.learner|discriminator`) hold their
  first update until they know it (services/update/assembler.py `expected_actors`), so the
  first batch is not made of whichever actor registered first.
- `<prefix>:run:done`: written by the launcher once it has logged the last update. The
  services wrote their final checkpoint at that update; they leave when they read this
  key (or after `linger_s`), exit 0, and compose's `restart: on-failure` leaves them down.

Both keys are removed by the services when they start, so a reused Redis cannot end or
size a new run with an old run's values.

Redis keeps nothing on disk in the compose cluster (`--save ""`, no append-only file), so a
restarted Redis has lost the count: a service restarted after that would hold its first
update for good (found by `deploy/compose-check.sh --chaos`: a discriminator killed after a
Redis kill). The launcher therefore writes the count again whenever it is missing
(`ensure_num_actors`, every `ActorCountKeeper` period), as the services re-publish weights
that Redis lost.

The two reads the services poll every second (`num_actors`, `done`) answer "not known yet"
(None, False) while Redis is unreachable, and the poll asks again a second later: a
restarting Redis (chaos, issue 38: SIGKILLed, its compose DNS name gone until it is back)
must not end a learner whose update loop is healthy, which then redid its updates since
the last checkpoint.
"""

from __future__ import annotations

import logging

import redis

log = logging.getLogger(__name__)


class RunState:
    def __init__(self, redis_url: str, prefix: str):
        self._r = redis.Redis.from_url(redis_url)
        self._num_actors = f"{prefix}:run:num_actors"
        self._done = f"{prefix}:run:done"
        self._unreachable = False  # logged once per outage

    def _polled(self, read, unknown):
        """`read()`, or `unknown` while Redis cannot be reached (module docstring)."""
        try:
            value = read()
        except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError) as exc:
            if not self._unreachable:
                log.warning("run state: Redis unreachable (%s); asking again every poll", exc)
            self._unreachable = True
            return unknown
        if self._unreachable:
            log.warning("run state: Redis reachable again")
        self._unreachable = False
        return value

    def reset(self) -> None:
        self._r.delete(self._num_actors, self._done)

    def publish_num_actors(self, n: int) -> None:
        self._r.set(self._num_actors, int(n))

    def ensure_num_actors(self, n: int) -> bool:
        """Write the count unless Redis holds one; True when it had to (Redis had lost it).
        False also while Redis cannot be reached (the next call tries again)."""
        try:
            return bool(self._r.set(self._num_actors, int(n), nx=True))
        except (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError):
            return False

    def num_actors(self) -> int | None:
        raw = self._polled(lambda: self._r.get(self._num_actors), None)
        return None if raw is None else int(raw)

    def mark_done(self) -> None:
        self._r.set(self._done, 1)

    def done(self) -> bool:
        return bool(self._polled(lambda: self._r.exists(self._done), False))

    def close(self) -> None:
        self._r.close()


class ActorCountKeeper:
    """The launcher's side of the actor count while a cluster run goes on: every `period_s`,
    `ensure_num_actors` (module docstring: a restarted Redis has lost it)."""

    def __init__(self, state: RunState, num_actors: int, period_s: float = 2.0):
        self.state = state
        self.num_actors = int(num_actors)
        self.period_s = float(period_s)
        self._last = float("-inf")
        self.rewrites = 0

    def tick(self, now: float) -> None:
        if now - self._last < self.period_s:
            return
        self._last = now
        if self.state.ensure_num_actors(self.num_actors):
            self.rewrites += 1
            log.warning("run state: Redis had lost the actor count (restarted); wrote %d again", self.num_actors)
