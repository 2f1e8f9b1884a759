"""Which TCP ports a local process listens on, read from /proc (Linux): the socket inodes of
/proc/PID/fd matched to the LISTEN rows of /proc/PID/net/tcp and tcp6. What the kernel says,
not an address some file claims (docs/reliability.md; the supervisor checks with it that a
port answering health checks is its own child's, tests that a group listens on loopback)."""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path

TCP_LISTEN = "0A"


def _address(hex_addr: str) -> str:
    raw = bytes.fromhex(hex_addr)
    # /proc prints each 32-bit word of the address in host (little-endian) byte order
    address = ipaddress.ip_address(b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4)))
    mapped = getattr(address, "ipv4_mapped", None)  # ::ffff:127.0.0.1 (a dual-stack socket's IPv4 bind)
    return str(mapped or address)


def listening_sockets(pid: int) -> set[tuple[str, int]]:
    """(address, port) of every TCP socket in LISTEN that process `pid` holds (empty when
    the process is gone or not readable)."""
    inodes = set()
    try:
        for fd in os.listdir(f"/proc/{pid}/fd"):
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    except OSError:
        return set()
    out = set()
    for table in ("tcp", "tcp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if len(parts) > 9 and parts[3] == TCP_LISTEN and parts[9] in inodes:
                hex_addr, hex_port = parts[1].split(":")
                out.add((_address(hex_addr), int(hex_port, 16)))
    return out
