"""Training data for N2M: augmented samples streamed from a rollout directory.

`N2MDataset(root, split="train")` loads the successful rollouts the manifest lists (the labels,
design §5), splits them *by rollout* into train / val (a seeded permutation of the rollouts,
never of views, so no scene is on both sides), and for each rollout selects its viewpoints once
(`augment.select_viewpoints`: ~1 s per rollout; cached on disk with `cache_dir`). An item is
one kept viewpoint: the points of S it sees (with `cache_dir`, the selection's own render of it,
stored once and memory-mapped, `view_cache`; else rendered on demand, ~16 ms), turned into
a sample by
`augment.make_sample`, with a generator seeded by (config.seed, rollout index, view, epoch) —
the same index gives the same sample until `set_epoch` changes the epoch. With
``outcome="failure"`` (or ``"any"``) it loads the failed rollouts instead (or as well): their
"label" is the pose the policy failed from, so they are not N2M training data, but their scene
clouds are free, unlabelled data for self-supervised pretraining (`n2m.pretrain`). With
``config.view_source == "simulator"`` a view is the head camera's capture at the viewpoint
(`sim_views`), captured once per rollout into `cache_dir` by `capture_workers` worker
processes (0: in this one).
Items are dicts:

=============  ===========  ===========================================================
key            shape        meaning
=============  ===========  ===========================================================
``cloud``      (8192, 6) f  xyz (m) + rgb (0–1) in the sample frame F (float32)
``label``      (3,) f       label base pose (x, y, θ) in F (float32)
``X_WF``       (3,) d       pose of F in world: label_W = se2_compose(X_WF, label) (float64)
``rollout``    () i         rollout index (manifest) the sample comes from
``view``       () i         kept-viewpoint number within that rollout
=============  ===========  ===========================================================

A corrupt or truncated rollout file raises `RolloutFormatError` naming it; with
``lenient=True`` it is skipped (listed in `dataset.errors`, with a warning) and the rest load.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from n2m_drake.n2m.data.augment import (
    AugmentConfig,
    ViewSet,
    capture_viewpoints,
    make_sample,
    sample_viewpoints,
    select_viewpoints,
)
from n2m_drake.n2m.data.render import SceneRenderer
from n2m_drake.n2m.data.rollouts import (
    Rollout,
    RolloutFormatError,
    load_rollout,
    read_manifest,
)
from n2m_drake.n2m.data.sim_views import SimulatorViews, ViewJob
from n2m_drake.n2m.data.view_cache import ViewIndices, cache_key, read_views, write_views

VIEW_STREAM = 21
SAMPLE_STREAM = 22
SPLITS = ("train", "val", "all")
OUTCOMES = ("success", "failure", "any")


def first_scenes(entries: list[dict], manifest: dict, num_scenes: int, root) -> list[dict]:
    """The entries (sorted by index) of scenes 0 … `num_scenes` − 1 of a scene-group
    collection, each scene's first ``per_scene`` (a scene may hold a few more: trials that were
    running when it got its share are kept by the collection)."""
    group = manifest.get("collect", {}).get("scenes", {})
    if "count" not in group:
        raise ValueError(f"{root}: max_scenes needs a collection by scenes (collect --scenes)")
    if num_scenes > group["count"]:
        raise ValueError(f"{root}: max_scenes {num_scenes} > the {group['count']} scenes collected")
    kept, per_scene = [], {}
    for e in entries:
        scene = e.get("scene")
        if scene is None or scene >= num_scenes or per_scene.get(scene, 0) >= group["per_scene"]:
            continue
        per_scene[scene] = per_scene.get(scene, 0) + 1
        kept.append(e)
    short = [k for k in range(num_scenes) if per_scene.get(k, 0) < group["per_scene"]]
    if short:
        raise ValueError(
            f"{root}: scene(s) {short} hold fewer than {group['per_scene']} rollouts (the "
            "collection spent their attempts short of their share); train on fewer scenes"
        )
    return kept


def split_rollouts(indices: list[int], val_fraction: float, seed: int) -> tuple[set, set]:
    """(train, val) sets of rollout indices: a seeded permutation, ceil(val_fraction · R)
    rollouts for validation (at least 1 when R >= 2 and val_fraction > 0)."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    order = [indices[i] for i in np.random.default_rng(seed).permutation(len(indices))]
    num_val = int(np.ceil(val_fraction * len(order))) if len(order) >= 2 else 0
    return set(order[num_val:]), set(order[:num_val])


class N2MDataset(Dataset):
    """See the module docstring."""

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        split: str = "train",
        val_fraction: float = 0.2,
        split_seed: int = 0,
        config: AugmentConfig | None = None,
        lenient: bool = False,
        cache_dir: str | os.PathLike | None = None,
        max_rollouts: int | None = None,
        max_scenes: int | None = None,
        outcome: str = "success",
        capture_workers: int = 1,
    ) -> None:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {OUTCOMES}, got {outcome!r}")
        self.root = Path(root)
        self.config = config if config is not None else AugmentConfig()
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.epoch = 0
        self.errors: list[str] = []
        manifest = read_manifest(self.root)
        wanted = {"success": (True,), "failure": (False,), "any": (True, False)}[outcome]
        entries = sorted(
            (e for e in manifest["rollouts"] if bool(e["success"]) in wanted and e.get("file")),
            key=lambda e: e["index"],
        )
        if max_scenes is not None:
            entries = first_scenes(entries, manifest, max_scenes, self.root)
        if max_rollouts is not None:
            entries = entries[:max_rollouts]
        train, val = split_rollouts([e["index"] for e in entries], val_fraction, split_seed)
        chosen = {"train": train, "val": val, "all": train | val}[split]
        self.rollouts: list[Rollout] = []
        files: list[Path] = []
        self.views: list[ViewSet] = []
        # Per rollout, its kept views' cached point indices (`view_cache`; None: rendered).
        self._view_indices: list[ViewIndices | None] = []
        for entry in entries:
            if entry["index"] not in chosen:
                continue
            try:
                rollout = load_rollout(self.root / entry["file"])
            except RolloutFormatError as e:
                if not lenient:
                    raise
                warnings.warn(f"skipping a bad rollout: {e}", stacklevel=2)
                self.errors.append(str(e))
                continue
            self.rollouts.append(rollout)
            files.append(self.root / entry["file"])
            views, indices = self._viewpoints(rollout, files[-1])
            self.views.append(views)
            self._view_indices.append(indices)
        self._items = [(r, k) for r, v in enumerate(self.views) for k in range(len(v.poses_WB))]
        self._renderers: dict[int, SceneRenderer] = {}
        self._sim_views: list[SimulatorViews] = []
        if self.config.view_source == "simulator":
            if self.cache_dir is None:
                raise ValueError("N2MDataset: simulator views need a cache_dir")
            self._sim_views = SimulatorViews.load_or_capture_all(
                [
                    ViewJob(
                        self.cache_dir,
                        path,
                        manifest["task"],
                        rollout.seed,
                        views.poses_WB,
                        self.config.voxel_m,
                        rollout.metadata.get("layout"),
                        rollout.metadata.get("scene_overrides"),
                    )
                    for rollout, views, path in zip(self.rollouts, self.views, files, strict=True)
                ],
                workers=capture_workers,
            )

    @property
    def item_rollouts(self) -> list[int]:
        """Each item's rollout (its position in `rollouts`), for grouping a rollout's views."""
        return [r for r, _ in self._items]

    @property
    def rollout_indices(self) -> list[int]:
        """Manifest indices of the rollouts in this split."""
        return [r.index for r in self.rollouts]

    def set_epoch(self, epoch: int) -> None:
        """Fresh random transforms and noise for every item (call once per epoch)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, i: int | tuple[int, int]) -> dict:
        """Item `i` of the current epoch, or of epoch e for ``i = (e, item)`` (what an
        `EpochSampler` yields, so persistent loader workers need no `set_epoch`)."""
        epoch, i = (self.epoch, i) if not isinstance(i, tuple) else i
        r, k = self._items[i]
        rollout = self.rollouts[r]
        pose = self.views[r].poses_WB[k]
        rng = np.random.default_rng([self.config.seed, rollout.index, k, epoch, SAMPLE_STREAM])
        if self._sim_views:
            view = self._sim_views[r].view(k)
            sample = make_sample(view, np.arange(len(view)), pose, rollout.X_WB, self.config, rng)
        else:
            indices, pixels = self._view(r, k)
            sample = make_sample(
                rollout.cloud,
                indices,
                pose,
                rollout.X_WB,
                self.config,
                rng,
                pixels=pixels,
                camera=rollout.camera,
            )
        return {
            "cloud": torch.from_numpy(sample.cloud),
            "label": torch.from_numpy(sample.label.astype(np.float32)),
            "X_WF": torch.from_numpy(sample.X_WF),
            "rollout": rollout.index,
            "view": k,
        }

    def view_cloud(self, r: int, k: int):
        """The world-frame points of rollout `r`'s kept viewpoint `k` (un-augmented): the
        simulator capture with simulator views, else the points of S the z-buffer keeps."""
        if self._sim_views:
            return self._sim_views[r].view(k)
        return self.rollouts[r].cloud.select(self._view(r, k)[0])

    def _view(self, r: int, k: int) -> tuple[np.ndarray, np.ndarray | None]:
        """The indices into S of the points rollout `r`'s kept viewpoint `k` sees, and their
        pixels: cached (no pixels: cached only where samples need none) or rendered now."""
        if self._view_indices[r] is not None:
            return self._view_indices[r].view(k), None
        rendered = self._renderer(r).render(self.views[r].poses_WB[k][None])
        return rendered.indices[0], rendered.pixels[0]

    def __getstate__(self) -> dict:
        # DataLoader workers get a copy without the renderers (rebuilt on demand, ~50 ms each).
        state = self.__dict__.copy()
        state["_renderers"] = {}
        return state

    def _renderer(self, r: int) -> SceneRenderer:
        if r not in self._renderers:
            self._renderers[r] = self._renderer_for(self.rollouts[r])
        return self._renderers[r]

    def _caches_indices(self) -> bool:
        """Whether kept views' point indices are cached (`view_cache`): with a cache
        directory, for views rendered from S whose samples need no pixels."""
        stitched = self.config.view_source == "stitched" and not self.config.snap_to_pixel_rays
        return self.cache_dir is not None and stitched

    def _viewpoints(self, rollout: Rollout, path: Path) -> tuple[ViewSet, ViewIndices | None]:
        """The rollout's viewpoint selection and its cached view indices, from the cache or
        computed (and cached)."""
        key = cache_key(self.config, path) if self.cache_dir is not None else None
        views = read_views(self.cache_dir, key) if key is not None else None
        keep = self._caches_indices()
        if views is not None:
            if not keep:
                return views, None
            indices = ViewIndices.read(self.cache_dir, key, len(views.poses_WB))
            if indices is None:  # a selection cached without them: its kept views rendered
                rendered = self._renderer_for(rollout).render(views.poses_WB)
                indices = self._write_indices(key, rendered.indices)
            return views, indices
        rng = np.random.default_rng([self.config.seed, rollout.index, VIEW_STREAM])
        if self.config.num_viewpoints == 0:
            try:
                candidates = capture_viewpoints(rollout.metadata)
            except ValueError as e:
                raise ValueError(f"{path}: {e}") from None
        else:
            candidates = sample_viewpoints(rollout.X_WB, self.config, rng)
        views = select_viewpoints(
            self._renderer_for(rollout),
            rollout.cloud.xyz,
            rollout.p_WTarget,
            candidates,
            self.config,
            keep_indices=keep,
        )
        if key is None:
            return views, None
        # The indices first: a selection entry without them is completed on the next load.
        indices = self._write_indices(key, views.indices) if keep else None
        views.indices = views.pixels = None
        try:
            write_views(self.cache_dir, key, views)
        except OSError as e:
            warnings.warn(f"N2MDataset: cannot cache {key} in {self.cache_dir} ({e})", stacklevel=2)
        return views, indices

    def _write_indices(self, key: str, views: list[np.ndarray]) -> ViewIndices | None:
        """Caches the kept views' indices; None (items are then rendered) where the cache
        cannot be written: it only saves time."""
        try:
            return ViewIndices.write(self.cache_dir, key, views)
        except OSError as e:
            warnings.warn(
                f"N2MDataset: cannot cache the view indices of {key} in {self.cache_dir} ({e}); "
                "its items are rendered",
                stacklevel=2,
            )
            return None

    def _renderer_for(self, rollout: Rollout) -> SceneRenderer:
        return SceneRenderer(rollout.cloud.xyz, rollout.camera, self.config.render)
