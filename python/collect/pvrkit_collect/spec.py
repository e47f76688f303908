"""Reading the JSON specs the Rust side hands to the Python front ends
(`evaluate`, `figures`, `inspect`): a file that is missing or not JSON is a
UsageError naming it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .errors import UsageError


def read_spec(path: Path, what: str) -> Any:
    """The parsed JSON of `path`, the `what` spec (for the message)."""
    try:
        return json.loads(path.read_text())
    except OSError as error:
        raise UsageError(f"cannot read the {what} spec {path}: {error.strerror}") from None
    except json.JSONDecodeError as error:
        raise UsageError(f"{path}: not JSON: {error}") from None
