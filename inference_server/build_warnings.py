"""Warnings raised while a serving path is built (tracer, ONNX exporter, inductor's own imports).

Expected and not the user's to act on: they go to the debug log instead of the console. Shared by
engine.py (the ONNX export) and compiled_3d.py (inductor compiles).
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Iterator

log = logging.getLogger("deepracing.server")


@contextlib.contextmanager
def warnings_as_log() -> Iterator[None]:
    """Tracer/exporter warnings are expected while building a path; log them instead of printing."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    for w in caught[:3]:
        log.debug("while building an inference path: %s", w.message)
