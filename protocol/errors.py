"""Errors every role raises for user mistakes; the CLI prints them as one line, not a traceback."""


class UsageError(Exception):
    """A mistake in what the user asked for (bad path, bad option value, bad config)."""
