"""The UDP listener: its own thread, a large kernel buffer, one preallocated receive buffer.

It does as little as possible per datagram — receive into the buffer, stamp it on the
``protocol.clock_now.now_ns()`` clock, copy the bytes out, hand them on — so that decoding, publishing
and recording (the pipeline thread) can never make the socket overflow.

The stamp: on a busy machine the receiving thread may wake up milliseconds after the datagram
arrived (measured here: p90 ≈ 3.8 ms with two cores under load), which would show up directly
as clock-sync residuals. On Linux the kernel stamps each datagram on arrival (SO_TIMESTAMPNS,
CLOCK_REALTIME); the listener converts that to the monotonic clock with the offset between the
two clocks read at receipt. Elsewhere (or with ``kernel_timestamps=False``) the stamp is
``now_ns()`` right after ``recvfrom_into`` returns.

The wall clock may be slewed or stepped (NTP, a hypervisor's time sync) while datagrams wait in
the queue: those stamped before the adjustment and converted after it land off by the adjustment
(on a CI host, ten datagrams of a burst read 0.3–0.5 ms later than the thirteen after them). The
receive queue is FIFO, so arrival times never go back in queue order: a stamp is never earlier
than the one before it (``arrival_stamp``).
"""

from __future__ import annotations

import os
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable

from protocol.clock_now import now_ns

Sink = Callable[[int, bytes], None]
MAX_DATAGRAM = 65535
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux: SO_TIMESTAMPNS_OLD = SCM_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@qq")


def kernel_drops(sock: socket.socket) -> int | None:
    """Datagrams the kernel dropped on this socket (full receive buffer); None where unknown.

    Linux reports them per socket in /proc/net/udp{,6} (last column), found by the socket's inode.
    """
    if not sys.platform.startswith("linux"):
        return None
    inode = str(os.fstat(sock.fileno()).st_ino)
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(table) as f:
                next(f)
                for line in f:
                    cols = line.split()
                    if len(cols) >= 13 and cols[9] == inode:
                        return int(cols[12])
        except OSError:
            continue
    return None


def arrival_stamp(kernel_real_ns: int, t_mono: int, t_real: int, previous: int) -> int | None:
    """The kernel's wall-clock arrival stamp on the monotonic clock; None where it cannot be right.

    ``t_mono``/``t_real`` are the two clocks read at receipt. A stamp after receipt or more than 1 s
    before it means a stepped wall clock (None: the caller keeps its plain stamp). Arrival order is
    queue order, so the result is never earlier than ``previous`` (the stamp of the datagram before,
    itself no later than ``t_mono``).
    """
    k = kernel_real_ns - (t_real - t_mono)
    if not t_mono - 1_000_000_000 < k <= t_mono:
        return None
    return max(k, previous)


class UdpListener:
    """Receive game datagrams on ``host:port`` and pass ``(receive_time_ns, payload)`` to ``sink``."""

    def __init__(
        self,
        sink: Sink,
        host: str = "0.0.0.0",
        port: int = 20777,
        rcvbuf: int = 8 * 1024 * 1024,
        kernel_timestamps: bool = True,
    ):
        self.sink = sink
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        try:
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            from protocol.errors import UsageError

            raise UsageError(f"cannot listen for telemetry on UDP {host}:{port}: {exc.strerror or exc}") from None
        self.rcvbuf = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self.host, self.port = host, self.sock.getsockname()[1]
        self.kernel_timestamps = False
        if kernel_timestamps and sys.platform.startswith("linux"):
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                self.kernel_timestamps = True
            except OSError:
                pass
        self.sock.settimeout(0.2)  # so the thread notices stop() quickly
        self.received = 0
        self.bytes = 0
        self.truncated = 0
        self.stamp_fallbacks = 0
        self._final_drops: int | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"udp-{self.port}", daemon=True)

    def start(self) -> UdpListener:
        self._thread.start()
        return self

    def _run(self) -> None:
        if self.kernel_timestamps:
            self._run_kernel_stamped()
            return
        buf = bytearray(MAX_DATAGRAM)
        view = memoryview(buf)
        recv = self.sock.recvfrom_into
        sink = self.sink
        now = now_ns
        while not self._stop.is_set():
            try:
                n, _ = recv(buf)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            t = now()
            self.received += 1
            self.bytes += n
            sink(t, bytes(view[:n]))

    def _run_kernel_stamped(self) -> None:
        buf = bytearray(MAX_DATAGRAM)
        view = memoryview(buf)
        recv = self.sock.recvmsg_into
        bufs = [buf]
        sink = self.sink
        mono, real = now_ns, time.time_ns
        unpack = _TIMESPEC.unpack_from
        level = socket.SOL_SOCKET
        previous = 0
        while not self._stop.is_set():
            try:
                n, anc, flags, _ = recv(bufs, 64)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            t_mono = mono()
            t_real = real()
            t = t_mono
            for lvl, typ, data in anc:
                if lvl == level and typ == SO_TIMESTAMPNS and len(data) >= 16:
                    sec, nsec = unpack(data)
                    k = arrival_stamp(sec * 1_000_000_000 + nsec, t_mono, t_real, previous)
                    if k is None:  # a stepped wall clock: keep the plain stamp
                        self.stamp_fallbacks += 1
                    else:
                        t = k
            previous = t
            if flags & socket.MSG_TRUNC:
                self.truncated += 1
            self.received += 1
            self.bytes += n
            sink(t, bytes(view[:n]))

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped on this socket so far (the last value once stopped)."""
        if self.sock.fileno() < 0:
            return self._final_drops
        return kernel_drops(self.sock)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        if self.sock.fileno() >= 0:
            self._final_drops = kernel_drops(self.sock)
            self.sock.close()
