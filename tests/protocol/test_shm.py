import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest

from protocol.shm import ScreenBuffer, VirtualJoystick


def test_screen_reader_sees_consistent_frames_while_writer_runs():
    name = uuid.uuid4().hex[:12]
    with ScreenBuffer(name, 64, 32, create=True) as writer, ScreenBuffer(name) as reader:
        assert reader.read() is None
        stop = threading.Event()

        deadline = time.monotonic() + 20

        def write() -> None:
            # until the reader has its frames (not a fixed count: on a busy box 2,000 writes could all
            # land before the reader thread first runs, and it would see none)
            i = 0
            while not stop.is_set() and time.monotonic() < deadline:
                i += 1
                writer.write(np.full((32, 64, 3), i % 251, np.uint8), sim_time=i / 60)

        t = threading.Thread(target=write)
        t.start()
        seen = 0
        try:
            while seen < 200 and time.monotonic() < deadline:
                f = reader.read()
                if f is not None:
                    # every pixel of a frame comes from the same write
                    assert f.image.min() == f.image.max()
                    seen += 1
        finally:
            stop.set()
            t.join(timeout=10)
        assert seen > 0
        assert reader.frame_counter >= 1


def test_read_with_processes_live_pixels():
    name = uuid.uuid4().hex[:12]
    with ScreenBuffer(name, 8, 4, create=True) as writer, ScreenBuffer(name) as reader:
        assert reader.read_with(lambda px: px.sum()) is None
        writer.write(np.full((4, 8, 3), 2, np.uint8), sim_time=1.5, timestamp_ns=77)
        total, counter, ts, sim_time = reader.read_with(lambda px: int(px.sum()))
        assert (total, counter, ts, sim_time) == (4 * 8 * 3 * 2, 1, 77, 1.5)


def test_joystick_crosses_processes():
    name = uuid.uuid4().hex[:12]
    with VirtualJoystick(name, create=True) as joy:
        code = (
            "from protocol.shm import VirtualJoystick;"
            f"j=VirtualJoystick({name!r}); j.write(0.25, 0.75, 0.0, sequence=9); j.close()"
        )
        subprocess.run([sys.executable, "-c", code], check=True, timeout=30)
        s = joy.read()
        assert (s.steer, s.throttle, s.brake, s.sequence) == (0.25, 0.75, 0.0, 9)
        # the writer clamps out-of-range axes
        joy.write(3.0, -1.0, 2.0)
        s = joy.read()
        assert (s.steer, s.throttle, s.brake) == (1.0, 0.0, 1.0)


def test_attaching_to_a_missing_screen_says_what_to_do():
    with pytest.raises(FileNotFoundError, match="simulator running"):
        ScreenBuffer("missing-" + uuid.uuid4().hex[:8])
