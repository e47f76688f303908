"""Errors the command line turns into messages instead of tracebacks, and the exit codes."""

EXIT_OK = 0
EXIT_FAILED = 1  # recording started but did not finish
EXIT_USAGE = 2  # bad input, refused before any work
EXIT_INTERRUPTED = 130  # Ctrl-C or SIGTERM (128 + SIGINT, as shells report it)


class UsageError(Exception):
    """Bad input (unknown task or camera, unwritable --out, ...): `error: ...`, exit 2."""


class RecordingError(Exception):
    """Recording started but could not finish (a worker failed or died): exit 1."""
