"""Where the repository's folders are, and how a path written in a scenario is read.

Paths in scenarios (checkpoints, demo folders) are absolute or relative to the repository
root, so a scenario means the same thing from any working directory.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
MODELS_DIR = REPO_ROOT / "models"
DIAGRAMS_DIR = REPO_ROOT / "diagrams"
ARTIFACTS_DIR = REPO_ROOT / "artifacts"
OUTPUTS_DIR = REPO_ROOT / "outputs"


def repo_path(path: str | os.PathLike) -> Path:
    """`path` if it is absolute, else `REPO_ROOT / path`."""
    p = Path(path)
    return p if p.is_absolute() else REPO_ROOT / p
