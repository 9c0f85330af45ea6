"""Which live server serves which car: rendezvous (highest-random-weight) hashing over the live set.

Every server computes ``owner(car, live)`` from the same inputs (the car id and the names in the
``deepracing/v1/alive/server/*`` liveliness tokens), so all agree without talking to each other.
Removing a server moves only the cars it owned (each to its next-highest server); adding one takes
from each of the others only the cars that now hash highest to it. The hash is BLAKE2b, not
Python's ``hash`` (salted per process), so two processes agree.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Iterable


def weight(car: str, server: str) -> int:
    """The pair's pseudo-random weight: 64 bits of BLAKE2b over ``car`` NUL ``server``."""
    digest = hashlib.blake2b(f"{car}\0{server}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owner(car: str, servers: Iterable[str]) -> str | None:
    """The server with the highest weight for ``car`` (ties, which need a 64-bit collision, by name); None if none."""
    best: tuple[int, str] | None = None
    for s in servers:
        key = (weight(car, s), s)
        if best is None or key > best:
            best = key
    return None if best is None else best[1]


def assign(cars: Iterable[str], servers: Iterable[str]) -> dict[str, str | None]:
    """Each car's owner among ``servers``."""
    live = sorted(set(servers))
    return {car: owner(car, live) for car in cars}


class Shard:
    """This server's view of the live set and of the cars it owns (thread-safe, cached per car).

    ``mode="all"`` owns every car (one server, or several each serving everything: the old behaviour).
    In ``"auto"`` this server owns nothing until :meth:`join` (its token is declared after warm-up,
    and until then the others do not count it either).
    """

    def __init__(self, name: str, mode: str = "auto"):
        if mode not in ("auto", "all"):
            raise ValueError(f"shard mode {mode!r} is not auto or all")
        self.name = name
        self.mode = mode
        self._lock = threading.Lock()
        self._others: set[str] = set()
        self._joined = False
        self._cache: dict[str, bool] = {}
        self.changes = 0  # membership changes seen (for the status line and tests)

    def join(self) -> None:
        with self._lock:
            self._joined = True
            self._cache.clear()

    def leave(self) -> None:
        with self._lock:
            self._joined = False
            self._cache.clear()

    def server_up(self, name: str) -> None:
        if name == self.name:
            return
        with self._lock:
            if name not in self._others:
                self._others.add(name)
                self._cache.clear()
                self.changes += 1

    def server_down(self, name: str) -> None:
        with self._lock:
            if name in self._others:
                self._others.discard(name)
                self._cache.clear()
                self.changes += 1

    def live(self) -> list[str]:
        with self._lock:
            return sorted(self._others | ({self.name} if self._joined else set()))

    def owns(self, car: str) -> bool:
        """Whether this server serves ``car`` now (one dict lookup on the frame path once cached)."""
        if self.mode == "all":
            return True
        got = self._cache.get(car)
        if got is not None:
            return got
        with self._lock:
            if not self._joined:
                return False
            mine = owner(car, self._others | {self.name}) == self.name
            self._cache[car] = mine
            return mine
