"""Errors the command line turns into messages instead of tracebacks."""


class UsageError(Exception):
    """Bad input (unknown task or camera, unwritable --out, ...): `error: ...`, exit 2."""


class RecordingError(Exception):
    """Recording started but could not finish (a worker failed or died): exit 1."""
