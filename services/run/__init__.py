"""Wiring a run: the launcher, the local supervisor, one service as its own process (`serve`),
the view of a remote service, the run state in Redis, Ctrl-C / SIGTERM handling. The top of
the service packages: it imports the hosts, and only the commands import it."""
