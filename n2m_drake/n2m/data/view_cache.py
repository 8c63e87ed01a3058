"""The on-disk cache of a rollout's training views: its viewpoint selection, and the points of
S each kept viewpoint sees.

Selecting a rollout's viewpoints (`augment.select_viewpoints`) renders S from ~300 candidates:
~1 s per rollout, kept in ``<stem>_<digest>.npz``. An item of `N2MDataset` is one kept
viewpoint, and turning it into a sample starts by rendering S from it again: ~16 ms of the
~19 ms an item costs, which made training loader-bound (one loader worker beside the network on
a 2-core machine: ~55 items/s against ~110 the network trains on). The render depends only on
S, the camera, the render settings and the viewpoint, so it is the same every epoch: the
selection's own renders of its kept viewpoints are stored once, ``<stem>_<digest>.indices.npy``
(every kept view's point indices, int32, concatenated, in the render's order) and
``<stem>_<digest>.offsets.npy`` (int64, view k is ``indices[offsets[k]:offsets[k + 1]]``), and
read back memory-mapped (~0.05 ms a view). They are the render's exact output (the order
too), so the samples are bit-identical to rendering. Size: ~20 MB per rollout of 500k points
(~130 kept views of ~43k points), ~2 GB for 100 rollouts, per set of view settings: the
settings include the augmentation seed (`n2m.train --seed`), so runs share entries only when
their seed and view settings agree.

The digest covers the rollout file's bytes and the settings that decide the selection
(`VIEW_FIELDS`, render settings included), and the index files' names add the renderer's
version (`render.RENDER_VERSION`), so another S, other settings or a changed renderer never
read a stale entry; a missing, truncated or inconsistent entry is recomputed, never trusted.
Every file is written atomically, the offsets last, so an interrupted write leaves no entry
that reads. The cache only saves time: where it cannot be written (a full disk, a read-only
directory) `N2MDataset` warns and renders instead.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
from pathlib import Path

import numpy as np

from n2m_drake.n2m.data.augment import AugmentConfig, ViewSet
from n2m_drake.n2m.data.render import RENDER_VERSION
from n2m_drake.runs import write_atomic

# Config fields that decide the viewpoint selection (the rest only affect samples).
VIEW_FIELDS = (
    "num_viewpoints",
    "area_half_size_m",
    "yaw_half_range_deg",
    "occupancy_resolution_m",
    "occupancy_min_height_m",
    "occupancy_max_height_m",
    "footprint_inflation_m",
    "occlusion_tolerance_m",
    "min_points",
    "render",
    "seed",
)
CACHE_VERSION = 1


def cache_key(config: AugmentConfig, path: Path) -> str:
    """The cache entry's file stem for rollout file `path` under `config`."""
    fields = {f: dataclasses.asdict(config)[f] for f in VIEW_FIELDS}
    digest = hashlib.sha1(Path(path).read_bytes())
    digest.update(json.dumps([CACHE_VERSION, fields], sort_keys=True).encode())
    return f"{Path(path).stem}_{digest.hexdigest()[:16]}"


def read_views(cache_dir: Path, key: str) -> ViewSet | None:
    """The cached selection (None: absent or unreadable, to be recomputed)."""
    path = cache_dir / f"{key}.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            return ViewSet(data["candidates"], data["status"], data["poses_WB"])
    except (OSError, ValueError, KeyError, EOFError):
        return None


def write_views(cache_dir: Path, key: str, views: ViewSet) -> None:
    """Stores the selection (candidates, their status, the kept poses; not the indices)."""
    buffer = io.BytesIO()
    np.savez(buffer, candidates=views.candidates, status=views.status, poses_WB=views.poses_WB)
    write_atomic(cache_dir / f"{key}.npz", buffer.getvalue())


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


class ViewIndices:
    """The cached point indices of one rollout's kept views, memory-mapped on first use.

    Pickles without the mapping (a DataLoader worker reopens it), so workers share the pages.
    """

    def __init__(self, cache_dir: Path, key: str) -> None:
        stem = f"{key}_render{RENDER_VERSION}"
        self.indices_path = cache_dir / f"{stem}.indices.npy"
        self.offsets_path = cache_dir / f"{stem}.offsets.npy"
        self._indices: np.ndarray | None = None
        self._offsets: np.ndarray | None = None

    @classmethod
    def write(cls, cache_dir: Path, key: str, views: list[np.ndarray]) -> ViewIndices:
        """Stores `views` (one index array per kept view, in order) and returns the entry."""
        entry = cls(cache_dir, key)
        lengths = np.array([len(v) for v in views], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        flat = np.concatenate(views) if views else np.empty(0, dtype=np.int64)
        if len(flat) and (flat.min() < 0 or flat.max() > np.iinfo(np.int32).max):
            raise ValueError(f"view indices of {key} do not fit int32")
        write_atomic(entry.indices_path, _npy_bytes(flat.astype(np.int32)))
        write_atomic(entry.offsets_path, _npy_bytes(offsets))
        return entry

    @classmethod
    def read(cls, cache_dir: Path, key: str, num_views: int) -> ViewIndices | None:
        """The entry if it is complete and holds `num_views` views (None: absent or
        inconsistent, to be recomputed). The values are not scanned (~20 MB a rollout): the
        key's digest already ties them to this S and these settings."""
        entry = cls(cache_dir, key)
        try:
            entry._open()
        except (OSError, ValueError, EOFError):
            return None
        offsets, indices = entry._offsets, entry._indices
        consistent = (
            offsets.ndim == 1
            and offsets.dtype == np.int64
            and len(offsets) == num_views + 1
            and offsets[0] == 0
            and np.all(np.diff(offsets) >= 0)
            and indices.ndim == 1
            and indices.dtype == np.int32
            and offsets[-1] == len(indices)
        )
        return entry if consistent else None  # the checked map stays open (not pickled)

    def _open(self) -> None:
        if self._indices is None:
            self._offsets = np.load(self.offsets_path, allow_pickle=False)
            self._indices = np.load(self.indices_path, mmap_mode="r", allow_pickle=False)

    def view(self, k: int) -> np.ndarray:
        """View k's point indices into S (int64, a copy), in the render's order."""
        self._open()
        return np.asarray(self._indices[self._offsets[k] : self._offsets[k + 1]], dtype=np.int64)

    def __getstate__(self) -> dict:
        return self.__dict__ | {"_indices": None, "_offsets": None}
