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


def shipped_policy(task: str, name: str = "cnn") -> str:
    """The repo-relative checkpoint of task `task`'s shipped policy `name`."""
    return f"artifacts/policies/{task}/{name}.pt"


def shipped_n2m_checkpoint(task: str, policy: str = "cnn") -> str:
    """The repo-relative N2M checkpoint shipped for task `task`, trained on the rollouts of its
    shipped policy `policy` (N2M learns one policy's preference): ``<task>.pt`` for the
    default policy (the CNN), ``<task>_<policy>.pt`` for another."""
    return (
        f"artifacts/checkpoints/{task}.pt"
        if policy == "cnn"
        else (f"artifacts/checkpoints/{task}_{policy}.pt")
    )


def repo_path(path: str | os.PathLike) -> Path:
    """`path` if it is absolute, else `REPO_ROOT / path`."""
    p = Path(path)
    return p if p.is_absolute() else REPO_ROOT / p
