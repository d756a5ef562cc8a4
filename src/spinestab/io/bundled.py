"""Files shipped in the package (``spinestab/data``)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def bundled_path(name: str) -> Path:
    """Path of a file shipped in ``spinestab/data``."""
    return Path(str(resources.files("spinestab") / "data" / name))
