"""The robots of example-robot-data (installed as a test dependency): their URDF files."""

from __future__ import annotations

import importlib.metadata
from pathlib import Path


def robot_file(relative: str) -> Path:
    """A URDF of the example-robot-data package, by its path inside the package's robots folder."""
    dist = importlib.metadata.distribution("example-robot-data")
    for f in dist.files or []:
        if str(f).endswith(relative):
            return Path(str(dist.locate_file(f)))
    raise FileNotFoundError(f"example-robot-data has no {relative}")
