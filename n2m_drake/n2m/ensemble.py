"""Loading the checkpoints of an N2M ensemble (`N2MInference` with several models: every
member runs on the same point draws, their mixtures averaged).

The first checkpoint's settings (voxel size, point count, workspace crop: `InferenceConfig.
for_checkpoint`) make the input every member sees, so the members must agree on them, on the
task they place the robot for, on the grouping their encoders expect and on the shape of
their mixtures; `load_ensemble` refuses the first difference with a message that names it.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from n2m_drake.n2m.model import LoadedCheckpoint, N2MNet, load_checkpoint

# The `augment` entries that shape a member's input (`InferenceConfig.for_checkpoint`).
INPUT_KEYS = ("voxel_m", "num_points", "crop_radius_m", "crop_min_height_m")


def signature(task: str | None, augment: Mapping, model: N2MNet) -> dict:
    """What a network's input and output look like: the task it places the robot for, the
    `INPUT_KEYS` of its augmentation, its grouping levels and its mixture's shape."""
    head = model.config.head
    return {
        "task": task,
        **{key: augment.get(key) for key in INPUT_KEYS},
        "grouping": model.grouping_levels(),
        "num_components": head.num_components,
        "wrap_copies": head.wrap_copies,
    }


def input_signature(loaded: LoadedCheckpoint) -> dict:
    """A checkpoint's `signature`, from what it stored."""
    return signature(loaded.extra.get("task"), loaded.extra.get("augment", {}), loaded.model)


def load_ensemble(paths: Sequence[str | os.PathLike]) -> list[LoadedCheckpoint]:
    """The checkpoints at `paths` (the first sets the input), checked to fit together.

    Raises ValueError when a path is listed twice (it would weigh double) or a member differs
    from the first in task, input settings, grouping or mixture shape; `load_checkpoint`'s
    errors for a missing or corrupt file."""
    resolved = [Path(p).resolve() for p in paths]
    if not resolved:
        raise ValueError("an N2M ensemble needs at least one checkpoint")
    if len(set(resolved)) < len(resolved):
        raise ValueError(f"an N2M ensemble lists a checkpoint twice: {[str(p) for p in paths]}")
    members = [load_checkpoint(p) for p in paths]
    first = input_signature(members[0])
    for path, member in zip(paths[1:], members[1:], strict=True):
        theirs = input_signature(member)
        differing = [key for key in first if theirs[key] != first[key]]
        if differing:
            key = differing[0]
            raise ValueError(
                f"N2M ensemble: {path} differs from {paths[0]} in {key} "
                f"({theirs[key]!r} against {first[key]!r}); an ensemble's checkpoints must "
                f"share the task, the input settings, the grouping and the mixture's shape"
            )
    return members
