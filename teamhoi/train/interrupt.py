"""Ctrl-C and SIGTERM in the local trainers (`--single-process`, `--pipelined`).

The first SIGINT or SIGTERM is noted, not raised: the loop finishes the iteration in
progress (its state is then consistent: environments, learners and RNGs after a completed
update), checkpoints it, prints the command that resumes the run and exits 128 + signal
(130 for SIGINT, 143 for SIGTERM), as a shell reports a process a signal ended. A second
signal raises KeyboardInterrupt at once: the iteration in progress is given up and the run
resumes from its newest checkpoint on disk (checkpoints are written atomically, so an
interrupted save leaves the previous ones intact).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable

SIGNALS = (signal.SIGINT, signal.SIGTERM)


def exit_code(signum: int) -> int:
    """What a shell reports for a process ended by `signum` (130 SIGINT, 143 SIGTERM)."""
    return 128 + int(signum)


class StopRequest:
    """Within `with StopRequest() as stop:`, `stop.signum` is the first stop signal received
    (None until then); a second one raises KeyboardInterrupt."""

    def __init__(self, announce: Callable[[str], None] = print):
        self.signum: int | None = None
        self._announce = announce
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():  # signal handlers live in the main thread
            for sig in SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt(f"{signal.Signals(signum).name} again")
        self.signum = signum
        name = signal.Signals(signum).name
        self._announce(
            f"{name}: stopping after the iteration in progress, which is checkpointed ({name} again: "
            "stop at once, from the newest checkpoint on disk)"
        )

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else ""
