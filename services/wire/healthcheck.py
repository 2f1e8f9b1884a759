"""Compose healthchecks, exit 0 = healthy:

    python -m services.wire.healthcheck learner|discriminator [HOST:PORT]
    python -m services.wire.healthcheck ray-node HEAD_HOST:PORT

learner/discriminator: the service answers the standard gRPC health check with SERVING.
ray-node: the Ray head's GCS lists this host's raylet as ALIVE (a worker container is
healthy once it has joined, so the launcher, which sizes the run from the cluster's CPUs,
starts after every worker has; `ray health-check` only asks the head).

For learner/discriminator the The address defaults to the
address the service binds ($TEAMHOI_LEARNER_ADDRESS / $TEAMHOI_DISCRIMINATOR_ADDRESS, e.g.
learner:50051, which resolves to the container itself; the service listens on that
address only, not on the loopback), else its cluster port on the loopback."""

from __future__ import annotations

import os
import socket
import sys

from services.wire.auth import TlsFiles
from services.wire.grpc_util import DISCRIMINATOR_SERVICE, LEARNER_SERVICE, check_health

SERVICES = {
    "learner": (LEARNER_SERVICE, "TEAMHOI_LEARNER_ADDRESS", "127.0.0.1:50051"),
    "discriminator": (DISCRIMINATOR_SERVICE, "TEAMHOI_DISCRIMINATOR_ADDRESS", "127.0.0.1:50052"),
}


def ray_node_joined(head: str, timeout_s: float = 5.0) -> bool:
    """Whether the GCS at `head` lists a live raylet on this host's IP."""
    # Deferred (heavy): importing Ray costs seconds, and the learner and discriminator
    # containers run this probe every few seconds without ever needing it.
    import ray._private.services as ray_services
    from ray._raylet import GcsClient  # no public API reads the node table without a driver

    host, _, port = head.rpartition(":")
    gcs = GcsClient(address=f"{socket.gethostbyname(host)}:{port}")
    my_ip = ray_services.get_node_ip_address()
    nodes = gcs.get_all_node_info(timeout=timeout_s).values()
    return any(n.node_manager_address == my_ip and n.state == 0 for n in nodes)  # 0 = GcsNodeInfo.ALIVE


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["ray-node"] and len(argv) == 2:
        try:
            ok = ray_node_joined(argv[1])
        except Exception as exc:
            print(f"ray-node: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 1
        print(f"ray-node: {'joined' if ok else 'not joined'} {argv[1]}")
        return 0 if ok else 1
    if not argv or argv[0] not in SERVICES or len(argv) > 2:
        print(
            f"usage: python -m services.wire.healthcheck {{{'|'.join(SERVICES)}}} [HOST:PORT] | ray-node HEAD:PORT",
            file=sys.stderr,
        )
        return 2
    name, var, default = SERVICES[argv[0]]
    address = argv[1] if len(argv) > 1 else os.environ.get(var) or default
    host, _, port = address.rpartition(":")
    if host in ("0.0.0.0", "[::]", "::"):  # bound to every interface: ask over the loopback
        address = f"127.0.0.1:{port}"
    try:
        state = check_health(address, name, timeout_s=3.0, tls=TlsFiles.from_env())  # TLS: $TEAMHOI_TLS_CA
    except Exception as exc:  # unreachable, deadline: not healthy
        print(f"{argv[0]} at {address}: {type(exc).__name__}", file=sys.stderr)
        return 1
    print(f"{argv[0]} at {address}: {state}")
    return 0 if state == "SERVING" else 1


if __name__ == "__main__":
    sys.exit(main())
