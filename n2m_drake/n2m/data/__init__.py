"""N2M training data: raw rollouts → viewpoint augmentation → torch Dataset (design §5).

- `rollouts`: the versioned on-disk format (``manifest.json`` + ``rollout_<i>.npz``: scene cloud
  S, start pose, success, camera model, target, metadata), atomic writes, strict/lenient loading.
- `collect`: ``python -m n2m_drake.n2m.data.collect`` — S captured at each start pose in the
  collection region, then the policy runs; resumable, parallel, stops at N successes.
- `render`: `SceneRenderer`, the vectorized z-buffer that renders S from new head-camera poses.
- `augment`: `AugmentConfig`, viewpoint sampling and rejection (collision, out of view,
  occluded), samples (random planar transform, 8192 points, noise); `n2m.bench.bench_augment()`
  times it.
- `dataset`: `N2MDataset` (split by rollout, samples on demand).
- `loader`: `EpochSampler` and `make_dataloader` (persistent workers).
- `view_cache`: the on-disk cache of each rollout's viewpoint selection and of the points each
  kept viewpoint sees (the training views, memory-mapped: no render per item).
- `sim_views`: the simulator's own head camera at the augmented viewpoints (the upper bound).
- `fidelity`: rendered views against the real `RgbdSensor` (``python -m …fidelity``).
- `visualize`: ``python -m n2m_drake.n2m.data.visualize`` — a PNG of S, the label, the
  candidate viewpoints and a few augmented samples.
"""
