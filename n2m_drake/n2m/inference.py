"""N2M inference (design §5): ego-centric cloud in, a collision-free base pose out.

`N2MInference.predict(cloud_W, X_WB)`:

1. **filter** — the cloud (world frame, robot pixels already removed) is expressed in the
   current base frame B (the frame the network was trained in: a sample's frame is a robot
   frame), reduced to one point per 2 cm voxel (the mean of its points), and `num_points`
   voxels are drawn (seeded; with replacement when fewer remain) — the same voxel size and
   point count as the training samples (`AugmentConfig`); drawn points that are isolated
   (fewer than 2 other drawn voxels in the 3×3×3 block of 8 cm cells around them: all within
   8 cm per axis count, none beyond 16 cm; `perception.filters.grid_inlier_mask`) are
   replaced by redraws among the rest.
2. **forward** — FPS + kNN grouping and the network (bf16 autocast). With `num_draws` > 1
   the filter draws that many point sets from the same voxels and the network runs on them
   as one batch; their mixtures are averaged component by component
   (`GMMParams.average_over_batch`): test-time averaging over the point draw. Measured on
   pick's held-out scenes it barely steadies the prediction against the capture pose (the
   capture-shift median 0.050 m at 1 draw, 0.044 m at 2, 0.043 m at 4) for 1.6× / 2.7× the
   forward time, so the default is 1. `num_frames` > 1 likewise presents the draws in base
   frames displaced by a few cm and degrees and averages the predictions mapped back to B
   (`n2m.frames`); it steadies them no more. Given several models (an ensemble, loaded and
   checked by `n2m.ensemble.load_ensemble`), every one runs on the same draws and all their
   mixtures are averaged alike.
3. **sampling** — candidate poses: the mode means by decreasing weight, then (only when no
   mean is free) `num_samples` draws from the mixture ordered by decreasing density, then
   (only when none of those is free either) a round of `num_samples` draws from the mixture
   widened by each of `fallback_sigma_scales` in turn, again by decreasing density under
   the mixture itself; all mapped to world. The widened round is for a mode that sits in an
   obstacle's clearance with a narrow spread (seen on drop: the mode 0.2 m inside the bin's
   clearance, σ ≈ 0.1 m, none of 100 draws free; at 2σ 15–20 % of the draws were free).
4. **footprint** — the first candidate whose base rectangle is free in the 2 cm occupancy
   grid of the observation cloud (its points 5 cm – 2 m above the floor) is returned. When none is
   free the result says so (`collision_free=False`, pose = the best mode mean).

Every stage is timed (`InferenceResult.timing_ms`); the `n2m` bench section reports them.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from n2m_drake.cpu import native_bf16, torch_threads
from n2m_drake.n2m.data.augment import se2_apply, se2_compose, se2_inverse
from n2m_drake.n2m.frames import frames_B, in_frames
from n2m_drake.n2m.gmm import GMMParams
from n2m_drake.n2m.model import N2MNet, load_checkpoint
from n2m_drake.perception.cloud import PointCloudXYZRGB
from n2m_drake.perception.filters import VoxelGrid, grid_inlier_mask, workspace_mask
from n2m_drake.perception.occupancy import Footprint, FootprintChecker, OccupancyGrid

# Bumped whenever the same checkpoint and input give other poses (results keyed by it, e.g.
# `experiments.reposition`'s N2M column, are then run again). 2: the head's output layer in
# fp32 under bf16 autocast; 3: a round of widened draws when no candidate is free.
INFERENCE_VERSION = 3
DRAW_ORDERS = ("random", "world_hash")


@dataclass(frozen=True)
class InferenceConfig:
    """Inference settings.

    Attributes:
        voxel_m: voxel filter size (training samples use the same, `AugmentConfig.voxel_m`).
        outlier_cell_m, outlier_min_neighbors: outlier rule on the drawn points: a point with
            fewer than `outlier_min_neighbors` other drawn points in the 3×3×3 block of cells
            of this side around it is replaced (`grid_inlier_mask`; 0 neighbours: off). At
            8 cm / 2 it removes ~1.5 % of a head-camera view's points (isolated far-range
            points), about as many as Open3D's 4-neighbour 3σ statistical rule, at a fifth of
            the cost.
        num_points: points fed to the network (`AugmentConfig.num_points`).
        num_samples: mixture draws after the mode means (and per fallback round).
        fallback_sigma_scales: σ multipliers of the extra rounds of draws made while no
            candidate is free (Σ scaled by their squares; empty: none).
        occupancy_resolution_m, occupancy_min_height_m, occupancy_max_height_m: the grid the
            footprint is checked against.
        bf16: run the network under bf16 autocast; by default only where the CPU runs bf16
            natively (`n2m_drake.cpu.native_bf16`), fp32 elsewhere.
        seed: seeds the point draw and the mixture samples (the same input gives the same pose).
        num_draws: point sets drawn from the same voxels and run as one batch, their mixtures
            averaged (1: one draw, the training-time input; the first draw is the same
            whatever `num_draws` is).
        num_frames, frame_radius_m, frame_yaw_deg: test-time averaging over the frame. The
            draws are also expressed in num_frames − 1 frames F_k displaced from B (`frames_B`:
            origins on a circle of radius frame_radius_m, yaw alternately ±frame_yaw_deg),
            and every prediction is mapped back to B before the mixtures are averaged
            (components matched to the undisplaced one's: `GMMParams.in_frame`,
            `aligned_to_first`). Training applies a random planar transform to every sample
            (`AugmentConfig.rotation_half_range_deg`, `translation_radius_m`: ±30°, 0.3 m), so
            displacements within it are in distribution; far outside it they are not (a
            90° turn gives poses tens of cm off). The grouping is rigid-invariant and
            computed once. 1: B only. A probe of whether the capture-shift residual is the
            frame's doing: on 20 pick rollouts' scenes (325 shifted pairs, the 20-rollout
            M = 300 checkpoint) the capture-shift median was 0.056 m with one frame and
            0.054–0.056 m with 5 or 9 (0.15–0.2 m, ±15° or one of them zero), for 1.2–1.7×
            the inference time (a first version that turned the cloud by 90°, 180° and
            270°, outside the trained range, gave 0.086 m): the network is already
            nearly consistent across small frame changes, so the move comes from what the
            shifted camera sees, and the default is 1.
        crop_radius_m, crop_min_height_m: the workspace crop (`AugmentConfig`'s, which
            `for_checkpoint` copies): points farther from the base or lower are dropped first.
        draw_order: how the `num_points` voxels are drawn. "random": a seeded random draw
            (without replacement, or every voxel and random repeats when there are fewer), as
            training draws. "world_hash": the voxels ranked by a seeded hash of their
            world-anchored voxel key (`voxel_keys`), the first `num_points` taken (every voxel
            and the first in rank repeated, when fewer), and isolated points refilled in the
            same rank: for one capture a uniform random draw like "random", but two captures
            of one scene draw the same voxels where they see the same surface, so the draw no
            longer differs between them (needs `voxel_m`).
        num_threads: torch threads for the grouping and the network during a prediction
            (restored afterwards; None: the process's setting). One by default: on this
            2-core kind of machine a second thread saved ≤ 1.5 ms of the batch-1 forward when
            the host was idle and cost 8–10 ms when it was busy (the 2-thread team waits for
            a descheduled thread), so the in-process CLI runs as a trial worker does.
    """

    voxel_m: float = 0.02
    outlier_cell_m: float = 0.08
    outlier_min_neighbors: int = 2
    num_points: int = 8192
    num_samples: int = 100
    fallback_sigma_scales: tuple[float, ...] = (2.0,)
    occupancy_resolution_m: float = 0.02
    occupancy_min_height_m: float = 0.05
    occupancy_max_height_m: float = 2.0
    bf16: bool = field(default_factory=native_bf16)
    seed: int = 0
    num_draws: int = 1
    num_frames: int = 1
    frame_radius_m: float = 0.15
    frame_yaw_deg: float = 15.0
    crop_radius_m: float | None = None
    crop_min_height_m: float | None = None
    num_threads: int | None = 1
    draw_order: str = "random"

    def __post_init__(self) -> None:
        if self.num_frames < 1:
            raise ValueError(f"InferenceConfig.num_frames must be >= 1, got {self.num_frames}")
        if self.num_threads is not None and self.num_threads < 1:
            raise ValueError(
                f"InferenceConfig.num_threads must be >= 1 or None, got {self.num_threads}"
            )
        if self.draw_order not in DRAW_ORDERS:
            raise ValueError(
                f"InferenceConfig.draw_order must be one of {DRAW_ORDERS}, got {self.draw_order!r}"
            )
        if self.draw_order == "world_hash" and not self.voxel_m:
            raise ValueError(
                "InferenceConfig.draw_order 'world_hash' needs a voxel filter (voxel_m)"
            )

    @classmethod
    def for_checkpoint(cls, extra: dict, **overrides) -> InferenceConfig:
        """The settings a checkpoint was trained with (its ``augment`` entry: voxel size,
        number of points, workspace crop), with `overrides`."""
        augment = extra.get("augment", {})
        fields = {
            "voxel_m": augment.get("voxel_m", cls.voxel_m),
            "num_points": augment.get("num_points", cls.num_points),
            "crop_radius_m": augment.get("crop_radius_m"),
            "crop_min_height_m": augment.get("crop_min_height_m"),
        }
        return cls(**(fields | overrides))


@dataclass
class InferenceResult:
    """What one prediction produced.

    Attributes:
        X_WB: the chosen base pose (world), or the best mode mean when no candidate was free.
        collision_free: whether X_WB's footprint is free.
        candidates_tried: candidates checked up to and including the chosen one (all when none).
        weights, means_W, covariances: the mixture (K,), (K, 3) in world, (K, 3, 3) in the
            base frame's axes (θ unchanged by the frame change).
        candidates_W: the candidates generated, in world, in the order tried: the K mode means,
            followed by the num_samples draws when no mean was free, and by each fallback
            round's draws while none was free.
        timing_ms: filter / forward / sampling / footprint / total wall times.
        mixture: the network's GMMParams (batch of 1) in the observation's base frame.
    """

    X_WB: np.ndarray
    collision_free: bool
    candidates_tried: int
    weights: np.ndarray
    means_W: np.ndarray
    covariances: np.ndarray
    candidates_W: np.ndarray
    timing_ms: dict[str, float] = field(default_factory=dict)
    mixture: GMMParams | None = None

    def nll_W(self, poses_W: np.ndarray, X_WB: np.ndarray) -> np.ndarray:
        """−log p of world poses (n, 3) under the mixture, for the base pose X_WB the
        prediction was made from (densities are in the base frame: the frame change is rigid,
        so the value is the same)."""
        poses_B = se2_compose(se2_inverse(np.asarray(X_WB, dtype=np.float64)), poses_W)
        batch = torch.as_tensor(poses_B, dtype=torch.float32)[None]
        return -self.mixture.log_prob(batch)[0].numpy().astype(np.float64)


def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64's finalizer of uint64 values: a bijective, well-mixed hash."""
    z = x.astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def _hash_rank(keys: np.ndarray, salt: int, n: int) -> np.ndarray:
    """n indices into the voxels with world keys `keys`, by increasing seeded hash of the key:
    the first n (fewer voxels: all of them, then the first again, in rank)."""
    rank = np.argsort(_mix64(keys.astype(np.uint64) ^ _mix64(np.array([salt]))), kind="stable")
    return rank[:n] if len(rank) >= n else np.resize(rank, n)


def _draw(rng: np.random.Generator, k: int, n: int) -> np.ndarray:
    """n indices into k items: without replacement when k >= n, else all + random repeats."""
    if k >= n:
        return rng.choice(k, n, replace=False)
    return np.concatenate([rng.permutation(k), rng.integers(0, k, n - k)])


def _expm_symmetric(S: np.ndarray) -> np.ndarray:
    """expm of symmetric matrices (..., n, n) through their eigendecomposition: Σ = V e^Λ Vᵀ
    (float64; ~20× cheaper than `torch.linalg.matrix_exp` on a few 3 × 3 matrices)."""
    eigenvalues, V = np.linalg.eigh(S)
    return (V * np.exp(eigenvalues)[..., None, :]) @ np.swapaxes(V, -1, -2)


def _for_inference(model: N2MNet, bf16: bool) -> N2MNet:
    """An eval-mode copy of `model`; for bf16 autocast, with the Linear layers' weights stored
    in bf16. Autocast casts them to bf16 on every call anyway (the same values), so the
    outputs are identical and the ~20 casts per forward (~0.4 ms) are saved; the other
    layers (LayerNorm, embeddings' fp32 ops) keep fp32 as autocast wants, and so does the
    head's output layer, which runs outside autocast (`GMMHead.forward`)."""
    model = copy.deepcopy(model).eval()
    if bf16:
        for module in model.modules():
            if isinstance(module, torch.nn.Linear) and module is not model.head.out:
                module.to(torch.bfloat16)
    return model


class N2MInference:
    """Runs a trained N2MNet on clouds (see the module docstring)."""

    def __init__(
        self,
        model: N2MNet | Sequence[N2MNet],
        config: InferenceConfig | None = None,
        footprint: Footprint | None = None,
    ) -> None:
        self.config = config or InferenceConfig()
        members = [model] if isinstance(model, N2MNet) else list(model)
        if not members:
            raise ValueError("N2MInference needs a model")
        self.levels = members[0].grouping_levels()
        if any(m.grouping_levels() != self.levels for m in members[1:]):
            raise ValueError(
                "N2MInference: the ensemble's members group their clouds differently "
                f"({[m.grouping_levels() for m in members]}); they must share one grouping"
            )
        # An ensemble (several models): every member runs on the same draws and all the
        # mixtures are averaged as the draws' are.
        self.models = [_for_inference(m, self.config.bf16) for m in members]
        self.model = self.models[0]
        self.footprint = footprint or Footprint()

    @classmethod
    def from_checkpoint(cls, path, config: InferenceConfig | None = None) -> N2MInference:
        """Load a checkpoint written by `n2m.train` (clear errors: see `load_checkpoint`);
        without `config`, with the settings it was trained with (`for_checkpoint`)."""
        loaded = load_checkpoint(path)
        return cls(loaded.model, config or InferenceConfig.for_checkpoint(loaded.extra))

    def preprocess(self, cloud_W: PointCloudXYZRGB, X_WB: np.ndarray) -> np.ndarray:
        """The network's input for one draw: (num_points, 6) float32, xyz in B, rgb in [0, 1]
        (the first of `draws`)."""
        return self.draws(cloud_W, X_WB, 1)[0]

    def draws(
        self, cloud_W: PointCloudXYZRGB, X_WB: np.ndarray, num_draws: int | None = None
    ) -> np.ndarray:
        """`num_draws` (default: the config's) network inputs, (num_draws, num_points, 6).

        The crop and the voxel grid are computed once; then, per draw, `num_points` voxels are
        drawn and only their means are computed (the other ~30k voxels of a head-camera view
        are never used). The outlier rule runs on the drawn points (the density the network
        sees), ~1 ms, instead of on all the voxels (most of a 320 × 240 view is far, sparse
        surface): an outlier is replaced by a redraw among the inliers. One seeded generator
        makes the draws in turn, so draw 0 does not depend on `num_draws`.
        """
        c = self.config
        num_draws = c.num_draws if num_draws is None else num_draws
        if num_draws < 1:
            raise ValueError(f"N2M inference: num_draws must be >= 1, got {num_draws}")
        if len(cloud_W) == 0:
            raise ValueError("N2M inference: the observation cloud is empty")
        rng = np.random.default_rng(c.seed)
        if c.crop_radius_m is not None or c.crop_min_height_m is not None:
            cloud_W = cloud_W.select(
                workspace_mask(cloud_W.xyz, X_WB, c.crop_radius_m, c.crop_min_height_m)
            )
            if len(cloud_W) == 0:
                raise ValueError(
                    f"N2M inference: nothing of the observation lies within the workspace crop "
                    f"({c.crop_radius_m} m of the base, above {c.crop_min_height_m} m)"
                )
        voxels = VoxelGrid(cloud_W, c.voxel_m) if c.voxel_m else None
        X_BW = se2_inverse(X_WB)
        points = np.empty((num_draws, c.num_points, 6), dtype=np.float32)
        for k in range(num_draws):
            drawn = self._draw_points(cloud_W, voxels, rng, salt=c.seed * 1_000_003 + k)
            points[k, :, :3] = se2_apply(X_BW, drawn.xyz)
            points[k, :, 3:] = drawn.rgb.astype(np.float32) / 255.0
        return points

    def _draw_points(
        self,
        cloud_W: PointCloudXYZRGB,
        voxels: VoxelGrid | None,
        rng: np.random.Generator,
        salt: int = 0,
    ) -> PointCloudXYZRGB:
        """One draw of `num_points` voxel means (or points, without a voxel filter), with the
        isolated ones replaced (see `draws`; `salt` seeds a "world_hash" draw)."""
        c = self.config
        hashed = c.draw_order == "world_hash"
        if voxels is not None:
            if hashed:
                pick = _hash_rank(voxels.keys, salt, c.num_points)
            else:
                pick = _draw(rng, voxels.num_voxels, c.num_points)
            drawn, distinct = voxels.means(pick), voxels.num_voxels
        else:
            pick = _draw(rng, len(cloud_W), c.num_points)
            drawn, distinct = cloud_W.select(pick), len(cloud_W)
        if c.outlier_min_neighbors > 0:
            # With fewer points than num_points the draw repeats (its first `distinct` are all
            # of them, once): judge each point once, so copies do not count as neighbours.
            first = min(distinct, c.num_points)
            inlier = grid_inlier_mask(drawn.xyz[:first], c.outlier_cell_m, c.outlier_min_neighbors)
            if first < c.num_points:
                by_point = np.zeros(distinct, dtype=bool)
                by_point[pick[:first]] = inlier
                inlier = by_point[pick]
            if inlier.any() and not inlier.all():
                rows = np.flatnonzero(inlier)
                if hashed:  # the first inliers in rank (the draw is in rank order)
                    refill = np.resize(rows, c.num_points - len(rows))
                else:
                    refill = rows[_draw(rng, len(rows), c.num_points - len(rows))]
                drawn = drawn.select(np.concatenate([rows, refill]))
        return drawn

    def _free(self, cloud_W: PointCloudXYZRGB, poses_W: np.ndarray) -> np.ndarray:
        """Footprint-free flags of `poses_W` in the occupancy grid of `cloud_W`, built only
        over the cells those footprints can touch (the checks are exact: cells outside it
        cannot matter)."""
        c = self.config
        reach = self.footprint.max_radius_m(inflated=True) + 2 * c.occupancy_resolution_m
        lo, hi = poses_W[:, :2].min(axis=0) - reach, poses_W[:, :2].max(axis=0) + reach
        grid = OccupancyGrid.from_cloud(
            cloud_W,
            bounds=(lo, hi),
            resolution_m=c.occupancy_resolution_m,
            min_height_m=c.occupancy_min_height_m,
            max_height_m=c.occupancy_max_height_m,
        )
        return FootprintChecker(grid, self.footprint).are_free(poses_W)

    def predict(self, cloud_W: PointCloudXYZRGB, X_WB) -> InferenceResult:
        """The pose for `cloud_W` observed from base pose `X_WB` = [x, y, θ] (world)."""
        c = self.config
        X_WB = np.asarray(X_WB, dtype=np.float64).reshape(3)
        t0 = time.perf_counter()
        points = self.draws(cloud_W, X_WB)
        t1 = time.perf_counter()
        with (
            torch_threads(c.num_threads),
            torch.inference_mode(),
            torch.autocast("cpu", torch.bfloat16, enabled=c.bf16),
        ):
            groups = self.model.group(list(points))
            if c.num_frames > 1:
                X_BF = frames_B(c.num_frames, c.frame_radius_m, c.frame_yaw_deg)
                points, groups, X_BF = in_frames(points, groups, X_BF)
            inputs = torch.from_numpy(points)
            params = GMMParams.concatenate([m(inputs, groups) for m in self.models])
        if c.num_frames > 1:
            params = params.in_frame(torch.from_numpy(X_BF).repeat(len(self.models), 1))
        if params.batch_size > 1:
            params = params.aligned_to_first().average_over_batch()
        t2 = time.perf_counter()
        order = params.mode_order()[0].numpy()
        modes_W = se2_compose(X_WB, params.mode_means(order[None])[0].numpy().astype(np.float64))
        candidates_W = modes_W
        t3 = time.perf_counter()
        sampling_s = t3 - t2
        free = self._free(cloud_W, modes_W)
        footprint_s = time.perf_counter() - t3
        if c.num_samples > 0:
            # While nothing is free: N samples by decreasing density, first from the mixture,
            # then from it widened by each fallback scale.
            generator = torch.Generator().manual_seed(c.seed)
            for scale in (1.0, *c.fallback_sigma_scales):
                if free.any():
                    break
                t4 = time.perf_counter()
                samples = params.widened(scale).sample(c.num_samples, generator)
                density = params.log_prob(samples)[0].numpy()
                order_by_density = np.argsort(-density, kind="stable")
                samples_B = samples[0].numpy().astype(np.float64)[order_by_density]
                round_W = se2_compose(X_WB, samples_B)
                t5 = time.perf_counter()
                candidates_W = np.concatenate([candidates_W, round_W])
                free = np.concatenate([free, self._free(cloud_W, round_W)])
                sampling_s += t5 - t4
                footprint_s += time.perf_counter() - t5
        index = int(np.argmax(free)) if free.any() else None
        means_W = se2_compose(X_WB, params.means[0].numpy().astype(np.float64))
        return InferenceResult(
            X_WB=candidates_W[index if index is not None else 0].copy(),
            collision_free=index is not None,
            candidates_tried=len(candidates_W) if index is None else index + 1,
            weights=params.weights[0].numpy()[order],
            means_W=means_W[order],
            covariances=_expm_symmetric(params.S[0].double().numpy())[order],
            candidates_W=candidates_W,
            timing_ms={
                "filter": 1e3 * (t1 - t0),
                "forward": 1e3 * (t2 - t1),
                "sampling": 1e3 * sampling_s,
                "footprint": 1e3 * footprint_s,
                "total": 1e3 * (time.perf_counter() - t0),
            },
            mixture=params.detach(),
        )
