"""A free loopback port for a role the launcher starts (the demo, the benchmarks and the tests pick theirs here)."""

from __future__ import annotations

import socket


def free_port(kind: socket.SocketKind = socket.SOCK_STREAM) -> int:
    """A port nothing on 127.0.0.1 holds now (``kind``: SOCK_STREAM for Zenoh/HTTP, SOCK_DGRAM for UDP).

    Another process may take it before the role binds it; the roles' own bind errors say so."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
