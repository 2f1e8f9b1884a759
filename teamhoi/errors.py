"""The one exception a user's mistake raises: `UserError`.

A mistake in what the user gave (a file, a flag, a config value, a checkpoint) is reported in
one line naming the input and what is expected, never as a traceback (the developers' guide,
"bad input"). Code that detects such a mistake raises `UserError` (or a subclass:
`teamhoi.schema.ConfigError` for config values, `teamhoi.train.checkpoint.CheckpointError`
for unreadable checkpoints); `teamhoi.cli.main` prints its message as one line and exits 2,
and `--debug` shows the traceback instead.

A leaf module: it imports nothing, so every layer (schema, config, checkpoints, commands)
can raise it.
"""

from __future__ import annotations


class UserError(ValueError):
    """A mistake in the user's input; the message is one line naming the input and what is expected."""

    def one_line(self) -> str:
        """The message on one line (a multi-line cause, e.g. a YAML parser's, joined)."""
        return " ".join(part.strip() for part in str(self).splitlines() if part.strip())
