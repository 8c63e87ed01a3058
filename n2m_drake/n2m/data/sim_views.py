"""Training views rendered by the simulator's own head camera: the augmentation's upper bound.

The paper's viewpoint augmentation re-renders the stitched cloud S from virtual base poses (a
z-buffer over S: holes, resampling, what S never saw). Here we can do better than any real
robot could: rebuild the rollout's scene (its seed and layout fix scene and task state) and
capture the head camera — RenderEngineVtk, the very sensor N2M sees at run time — at the same
kept viewpoints. Training on those views (``AugmentConfig.view_source = "simulator"``,
``n2m.train --view_source simulator``) measures how much the paper's augmentation costs.

Captures are voxel-filtered in the world frame (``voxel_m``, the inference filter's size; the
sample pipeline voxel-filters again in its own frame, as it does for re-rendered views) and
cached per rollout as two ``.npy`` arrays (points, per-view offsets) read memory-mapped, so
loader workers share them through the page cache instead of each holding a copy.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import json
from pathlib import Path

import numpy as np

from n2m_drake.perception.cloud import PointCloudXYZRGB
from n2m_drake.perception.filters import voxel_downsample
from n2m_drake.policies.rollout import build_rollout, place_robot
from n2m_drake.pool import run_pool
from n2m_drake.runs import write_atomic
from n2m_drake.tasks import make_task

_VERSION = 1


def capture_views(
    task_name: str,
    seed: int,
    poses_WB: np.ndarray,
    voxel_m: float | None,
    layout: str | None = None,
    overrides: str | None = None,
) -> list[PointCloudXYZRGB]:
    """The head camera's world-frame clouds at `poses_WB` (n, 3) in trial `seed`'s scene (of
    `layout`, with the scenario `overrides` of its scene group: `Task.scenario`)."""
    task = make_task(task_name)
    station, _, diagram = build_rollout(
        task, task.make_expert(None), int(seed), layout=layout, overrides=overrides
    )
    context = diagram.CreateDefaultContext()
    views = []
    for X_WB in np.asarray(poses_WB, dtype=np.float64):
        place_robot(task, station, context, X_WB, int(seed))
        cloud = station.capture_cloud(context)
        views.append(voxel_downsample(cloud, voxel_m) if voxel_m else cloud)
    return views


class SimulatorViews:
    """The cached simulator captures of one rollout's kept viewpoints (see the module
    docstring); `view(k)` is viewpoint k's cloud."""

    def __init__(self, points: np.ndarray, offsets: np.ndarray) -> None:
        self._points = points  # (N, 6) float32: xyz (m, world) + rgb (0–255)
        self._offsets = offsets  # (n + 1,) int64

    def __len__(self) -> int:
        return len(self._offsets) - 1

    def view(self, k: int) -> PointCloudXYZRGB:
        rows = np.asarray(self._points[self._offsets[k] : self._offsets[k + 1]])
        return PointCloudXYZRGB(rows[:, :3].copy(), rows[:, 3:].astype(np.uint8))

    @classmethod
    def load_or_capture_all(cls, jobs: list[ViewJob], workers: int = 1) -> list[SimulatorViews]:
        """Each job's views: read from its cache entry (keyed by the rollout file, the poses and
        the voxel size), else captured and written atomically (a bad entry is recaptured). The
        missing entries are captured by `workers` recycled processes (`pool.run_pool`: Ctrl-C
        keeps every finished entry), so a first run over 100 rollouts × ~135 viewpoints (~70 ms
        a capture) takes minutes, not a quarter hour, and the stations the captures build
        (which Drake 1.51 never frees, ~28 MB each) go with their worker. ``workers=0``
        captures in this process (a debugger)."""
        missing = [job for job in jobs if _load(job) is None]
        if missing:
            queue = iter(missing)
            run_pool(
                _capture_entry, lambda _: next(queue, None), lambda job, _: None, workers=workers
            )
        return [_load_or_capture(job) for job in jobs]


@dataclasses.dataclass(frozen=True)
class ViewJob:
    """One rollout's cache entry: where, which scene (task, seed, layout, scenario overrides),
    which viewpoints."""

    cache_dir: Path
    rollout_file: Path
    task_name: str
    seed: int
    poses_WB: np.ndarray
    voxel_m: float | None
    layout: str | None = None
    overrides: str | None = None

    @functools.cached_property
    def paths(self) -> tuple[Path, Path]:
        """(points, offsets) files; the key hashes the rollout file once per job."""
        poses_WB = np.asarray(self.poses_WB, dtype=np.float64)
        digest = hashlib.sha1(self.rollout_file.read_bytes())
        digest.update(poses_WB.tobytes())
        digest.update(json.dumps([_VERSION, self.voxel_m]).encode())
        stem = f"{self.rollout_file.stem}_sim_{digest.hexdigest()[:16]}"
        return self.cache_dir / f"{stem}.points.npy", self.cache_dir / f"{stem}.offsets.npy"


def _load(job: ViewJob) -> SimulatorViews | None:
    points_path, offsets_path = job.paths
    try:
        offsets = np.load(offsets_path)
        points = np.load(points_path, mmap_mode="r")
    except (OSError, ValueError, EOFError):
        return None
    if len(offsets) == len(job.poses_WB) + 1 and points.shape == (offsets[-1], 6):
        return SimulatorViews(points, offsets)
    return None


def _load_or_capture(job: ViewJob) -> SimulatorViews:
    views = _load(job)  # `is None`, not falsiness: a rollout with no kept viewpoint has len 0
    return _capture(job) if views is None else views


def _capture(job: ViewJob) -> SimulatorViews:
    views = capture_views(
        job.task_name, job.seed, job.poses_WB, job.voxel_m, job.layout, job.overrides
    )
    offsets = np.concatenate([[0], np.cumsum([len(v) for v in views])]).astype(np.int64)
    rows = [np.column_stack([v.xyz, v.rgb]).astype(np.float32) for v in views]
    points = np.concatenate(rows) if rows else np.zeros((0, 6), np.float32)  # none kept
    job.cache_dir.mkdir(parents=True, exist_ok=True)
    # The points first: an offsets file is only ever beside its complete points.
    for path, array in zip(job.paths, (points, offsets), strict=True):
        buffer = io.BytesIO()
        np.save(buffer, array)
        write_atomic(path, buffer.getvalue())
    return _load(job)


def _capture_entry(job: ViewJob) -> None:
    _capture(job)  # a worker returns nothing: the parent reads the entry from the cache
