"""Fixtures of the F1 telemetry tests (helpers live in f1_helpers.py)."""

from f1_helpers import any_capture

__all__ = ["any_capture"]
