"""Argument checks every role's command shares, so a bad value is one line naming the flag, not a traceback.

The ``*_int``/``*_float``/``port`` functions are argparse ``type=`` callables (argparse turns their
``ArgumentTypeError`` into ``deepracing CMD: error: argument --flag: …``); ``ensure_tcp_port_free``
probes a port before a role spends seconds loading a model only to fail binding it; ``parse_size``
reads the ``WxH`` sizes of the agent's config and the simulator's screen.
"""

from __future__ import annotations

import argparse
import errno
import math
import socket
from collections.abc import Callable
from pathlib import Path

from protocol.errors import UsageError


def _number(kind: type, test: Callable[[float], bool], what: str) -> Callable[[str], int | float]:
    def convert(text: str) -> int | float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if isinstance(value, float) and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        if not test(value):
            raise argparse.ArgumentTypeError(f"{text} is not {what}")
        return value

    convert.__name__ = what  # argparse names the type in some messages
    return convert


positive_int = _number(int, lambda v: v > 0, "a positive integer")
nonneg_int = _number(int, lambda v: v >= 0, "an integer ≥ 0")
positive_float = _number(float, lambda v: v > 0, "a positive number")
nonneg_float = _number(float, lambda v: v >= 0, "a number ≥ 0")
unit_float = _number(float, lambda v: 0 <= v <= 1, "a number in [0, 1]")
port = _number(int, lambda v: 0 <= v <= 65535, "a port number (0–65535)")
real_float = _number(float, lambda v: True, "a number")
supersample_factor = _number(int, lambda v: 1 <= v <= 4, "an integer from 1 to 4")


def parse_size(text: str, max_pixels: int | None = None) -> tuple[int, int]:
    """``WxH`` (either case of x) → (width, height), each 1..8192 and at most ``max_pixels`` in all.

    ValueError naming ``text`` otherwise: a pydantic validator shows it as it is, a CLI puts its flag
    in front (``UsageError(f"--screen-size: {exc}")``)."""
    try:
        w, h = (int(p) for p in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size {text!r} is not WIDTHxHEIGHT, e.g. 200x66") from None
    if not (0 < w <= 8192 and 0 < h <= 8192):
        raise ValueError(f"size {text!r} out of range: width and height must be positive, at most 8192")
    if max_pixels is not None and w * h > max_pixels:
        raise ValueError(f"size {text!r} out of range: more than {max_pixels} pixels")
    return w, h


def size_arg(text: str) -> tuple[int, int]:
    """``parse_size`` as an argparse type: argparse names the flag in front of the message."""
    try:
        return parse_size(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def existing_file(text: str) -> Path:
    """A path that must name a file now (a checkpoint, a capture, a recording)."""
    p = Path(text)
    if not p.exists():
        raise argparse.ArgumentTypeError(f"{p} does not exist")
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"{p} is not a file")
    return p


def existing_path(text: str) -> Path:
    """A file or directory that must exist now."""
    p = Path(text)
    if not p.exists():
        raise argparse.ArgumentTypeError(f"{p} does not exist")
    return p


def ensure_tcp_port_free(host: str, port_: int, what: str, hint: str = "choose another port") -> None:
    """Raise a one-line UsageError when nothing could listen on ``host:port`` (port 0 checks the host alone)."""
    try:
        infos = socket.getaddrinfo(host or None, port_, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as exc:
        raise UsageError(f"{what}: cannot resolve host {host!r} ({exc})") from None
    family, _, proto, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM, proto) as s:
        # servers (uvicorn, Zenoh) set SO_REUSEADDR too: a port in TIME_WAIT is free for them
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise UsageError(f"{what}: port {port_} on {host} is already in use; {hint}") from None
            raise UsageError(f"{what}: cannot bind {host}:{port_} ({exc.strerror or exc}); {hint}") from None
