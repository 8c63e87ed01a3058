"""Viewpoint augmentation (design §5; paper §Data Augmentation + appendix), a plain numpy core.

For one raw datum (S, p) — the world-frame scene cloud and the label base pose p = (x, y, θ):

1. `sample_viewpoints`: M (default 300) base poses uniform in a square of ±`area_half_size_m`
   around p (axes of p's frame), yaw p.θ ± `yaw_half_range_deg`.
2. `select_viewpoints`: reject a viewpoint whose footprint collides with the occupancy grid of S
   (2 cm cells, points 5 cm–2 m high), whose target projects outside the image (or behind the
   camera, or out of depth range), or whose target is hidden: the z-buffer's minimum over the
   3×3 pixels around the target's pixel is nearer than the target by more than
   `occlusion_tolerance_m`, or the robot's own body covers that pixel. The official code skips
   the occlusion test; we don't. S is rendered from every surviving viewpoint with the head
   camera at X_WC = X_WB · X_BC (`render.SceneRenderer`), so the test costs nothing extra.
3. `make_sample`: the view's points and the label expressed in the viewpoint's robot frame B,
   then one random planar transform T (yaw ±`rotation_half_range_deg`, translation uniform in a
   disc of `translation_radius_m`) applied to both, an optional voxel filter (the predictor's
   2 cm preprocessing), `num_points` (8192) points drawn uniformly, Gaussian position and colour
   noise. The sample carries X_WF, the pose of its frame F in world, so
   `se2_compose(X_WF, label) == p` exactly (up to float64 rounding).

Poses are planar (x, y, θ) of the base frame B, θ wrapped to (−π, π]. Every random draw comes
from the generator passed in; `AugmentConfig.seed` seeds the ones the dataset makes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from n2m_drake.n2m.data.render import (
    CameraModel,
    RenderParams,
    SceneRenderer,
    camera_poses_W,
    snap_to_pixel_rays,
)
from n2m_drake.perception.cloud import PointCloudXYZRGB
from n2m_drake.perception.filters import voxel_downsample, workspace_mask
from n2m_drake.perception.occupancy import Footprint, FootprintChecker, OccupancyGrid
from n2m_drake.perception.stitch import wrap_angle

# Viewpoint status codes (`ViewSet.status`).
KEPT, COLLISION, OUT_OF_VIEW, OCCLUDED, TOO_FEW_POINTS = range(5)
STATUS_NAMES = ("kept", "collision", "target_out_of_view", "target_occluded", "too_few_points")


VIEW_SOURCES = ("stitched", "simulator")


@dataclass(frozen=True)
class AugmentConfig:
    """Every parameter of the augmentation (design §5 defaults).

    Attributes:
        num_viewpoints: M, candidate viewpoints per raw datum (the kept ones are fewer);
            0: no viewpoint augmentation, the candidates are the poses the rollout's scene was
            captured from (`capture_viewpoints`; the paper's "without augmentation" arm).
        area_half_size_m: candidates lie within ±this of the label pose, in its frame's axes.
        yaw_half_range_deg: candidate yaw = label yaw ± this.
        occupancy_*: the grid of S that footprints are checked against (design §5: 2 cm,
            points between 5 cm and 2 m).
        footprint_inflation_m: safety margin added around the base rectangle.
        occlusion_tolerance_m: the target (an object's centre) counts as occluded when the
            z-buffer at its pixel is nearer by more than this (the object's own near face is
            within ~8 cm of its centre).
        min_points: a view that sees fewer points of S is rejected.
        render: z-buffer depth-test settings (`render.RenderParams`).
        rotation_half_range_deg, translation_radius_m: the random planar transform T.
        snap_to_pixel_rays: move each rendered point onto its pixel's centre ray (keeping its
            depth), the real sensor's sampling pattern; off by default (the design keeps the
            original points). Measured: precision@2 cm 0.83 → 0.88, coverage@2 cm 0.71 → 0.70.
        voxel_m: voxel filter applied to each view before drawing points (None: off).
        num_points: points per sample (8192, the Point-BERT setting).
        position_noise_m: standard deviation of the Gaussian noise on each coordinate.
        color_noise: standard deviation of the Gaussian noise on each colour channel (0–1).
        seed: seeds the dataset's draws (viewpoints, transforms, noise).
        view_source: what a kept viewpoint's view is: ``"stitched"`` — S re-rendered by the
            z-buffer (the paper's augmentation, the default) — or ``"simulator"`` — the head
            camera captured at that viewpoint in the rollout's rebuilt scene
            (`n2m.data.sim_views`: the upper bound, what the robot would really see there).
        crop_radius_m, crop_min_height_m: the workspace crop applied to each view before
            anything else (`perception.filters.workspace_mask`): only points within this
            horizontal distance of the viewpoint's base and this high above the floor are
            kept (None: off, the paper's input). Inference applies the checkpoint's crop.
    """

    num_viewpoints: int = 300
    area_half_size_m: float = 2.0
    yaw_half_range_deg: float = 60.0
    occupancy_resolution_m: float = 0.02
    occupancy_min_height_m: float = 0.05
    occupancy_max_height_m: float = 2.0
    footprint_inflation_m: float = 0.0
    occlusion_tolerance_m: float = 0.10
    min_points: int = 1024
    render: RenderParams = field(default_factory=RenderParams)
    rotation_half_range_deg: float = 180.0
    translation_radius_m: float = 1.0
    snap_to_pixel_rays: bool = False
    voxel_m: float | None = 0.02
    num_points: int = 8192
    position_noise_m: float = 0.002
    color_noise: float = 0.02
    seed: int = 0
    view_source: str = "stitched"
    crop_radius_m: float | None = None
    crop_min_height_m: float | None = None

    def __post_init__(self) -> None:
        if self.view_source not in VIEW_SOURCES:
            raise ValueError(
                f"AugmentConfig.view_source must be one of {VIEW_SOURCES}, not {self.view_source!r}"
            )
        if self.view_source == "simulator" and self.snap_to_pixel_rays:
            raise ValueError("AugmentConfig: snap_to_pixel_rays applies to stitched views only")
        if self.num_viewpoints < 0:
            raise ValueError(
                f"AugmentConfig.num_viewpoints must be >= 0, got {self.num_viewpoints}"
            )
        if self.num_points < 1:
            raise ValueError(f"AugmentConfig.num_points must be >= 1, got {self.num_points}")
        for name in ("area_half_size_m", "translation_radius_m", "position_noise_m", "color_noise"):
            if getattr(self, name) < 0:
                raise ValueError(f"AugmentConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.voxel_m is not None and not self.voxel_m > 0:
            raise ValueError(f"AugmentConfig.voxel_m must be > 0 or None, got {self.voxel_m}")
        if self.crop_radius_m is not None and not self.crop_radius_m > 0:
            raise ValueError(
                f"AugmentConfig.crop_radius_m must be > 0 or None, got {self.crop_radius_m}"
            )


# -- planar transforms ------------------------------------------------------------------------


def se2_compose(X_AB: np.ndarray, X_BC: np.ndarray) -> np.ndarray:
    """X_AC = X_AB ∘ X_BC for planar poses (x, y, θ) (broadcasts over leading axes)."""
    a = np.asarray(X_AB, dtype=np.float64)
    b = np.asarray(X_BC, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def se2_inverse(X_AB: np.ndarray) -> np.ndarray:
    """X_BA for planar poses (x, y, θ)."""
    a = np.asarray(X_AB, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -(c * a[..., 0] + s * a[..., 1])
    y = s * a[..., 0] - c * a[..., 1]
    return np.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def se2_apply(X_AB: np.ndarray, p_B: np.ndarray) -> np.ndarray:
    """p_A = X_AB · p_B for (N, 3) points: rotate about z by θ, shift by (x, y); z unchanged.
    Float64 arithmetic, returned as float64."""
    x, y, theta = (float(v) for v in X_AB)
    p = np.asarray(p_B, dtype=np.float64).reshape(-1, 3)
    c, s = np.cos(theta), np.sin(theta)
    out = np.empty_like(p)
    out[:, 0] = c * p[:, 0] - s * p[:, 1] + x
    out[:, 1] = s * p[:, 0] + c * p[:, 1] + y
    out[:, 2] = p[:, 2]
    return out


# -- viewpoints -------------------------------------------------------------------------------


@dataclass
class ViewSet:
    """The viewpoints of one raw datum: all `candidates` (M, 3) with their `status` (M,) codes
    (KEPT, COLLISION, …), and for the kept ones their poses `poses_WB` (V, 3) and, if kept,
    the indices into S of the points each one sees and their pixels (`indices`, `pixels`:
    V arrays each, see `render.RenderResult`)."""

    candidates: np.ndarray
    status: np.ndarray
    poses_WB: np.ndarray
    indices: list[np.ndarray] | None = None
    pixels: list[np.ndarray] | None = None

    def counts(self) -> dict[str, int]:
        """How many candidates ended in each status."""
        return {n: int(np.sum(self.status == k)) for k, n in enumerate(STATUS_NAMES)}


def capture_viewpoints(metadata: dict) -> np.ndarray:
    """The base poses (P, 3) a rollout's scene cloud was captured from (its metadata's
    ``capture_poses_W``): the viewpoints of M = 0, no viewpoint augmentation."""
    poses = metadata.get("capture_poses_W")
    if not poses:
        raise ValueError(
            "num_viewpoints 0 (no viewpoint augmentation) trains on the rollout's own capture "
            "poses, and this rollout records none (collected with --capture start); use M >= 1"
        )
    return np.asarray(poses, dtype=np.float64).reshape(-1, 3)


def sample_viewpoints(label_W: np.ndarray, config: AugmentConfig, rng: np.random.Generator):
    """M candidate base poses (M, 3) around the label pose (see the module docstring)."""
    M = config.num_viewpoints
    offsets = np.zeros((M, 3))
    offsets[:, :2] = rng.uniform(-config.area_half_size_m, config.area_half_size_m, (M, 2))
    half = np.radians(config.yaw_half_range_deg)
    offsets[:, 2] = rng.uniform(-half, half, M)
    return se2_compose(np.asarray(label_W, dtype=np.float64), offsets)


def project_target(
    poses_WB: np.ndarray, camera: CameraModel, p_WTarget: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """For each base pose (V, 3): the target's z-depth in the head camera (V,) and whether it
    lands inside the image within the sensor's depth range (V,) bool."""
    X_WC = camera_poses_W(poses_WB, camera.X_BC)
    d = np.asarray(p_WTarget, dtype=np.float64) - X_WC[:, :3, 3]
    p_C = np.einsum("vji,vj->vi", X_WC[:, :3, :3], d)  # R_WCᵀ · (p − p_WC)
    z = p_C[:, 2]
    K = camera.intrinsics
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.floor(K.fx * p_C[:, 0] / z + K.cx)
        v = np.floor(K.fy * p_C[:, 1] / z + K.cy)
    inside = (z >= camera.z_near_m) & (z <= camera.z_far_m)
    inside &= (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    return z, inside


def footprint_checker(xyz_W: np.ndarray, config: AugmentConfig) -> FootprintChecker:
    """The occupancy grid of S and a footprint checker over it."""
    grid = OccupancyGrid.from_cloud(
        xyz_W,
        resolution_m=config.occupancy_resolution_m,
        min_height_m=config.occupancy_min_height_m,
        max_height_m=config.occupancy_max_height_m,
    )
    return FootprintChecker(grid, Footprint(inflation_m=config.footprint_inflation_m))


def select_viewpoints(
    renderer: SceneRenderer,
    xyz_W: np.ndarray,
    p_WTarget: np.ndarray,
    candidates: np.ndarray,
    config: AugmentConfig,
    *,
    checker: FootprintChecker | None = None,
    keep_indices: bool = True,
) -> ViewSet:
    """Applies the three rejections (collision, target out of view, target occluded) and the
    `min_points` floor to `candidates` (M, 3); renders S from the survivors of the first two."""
    candidates = np.asarray(candidates, dtype=np.float64).reshape(-1, 3)
    status = np.full(len(candidates), KEPT, dtype=np.int8)
    checker = checker if checker is not None else footprint_checker(xyz_W, config)
    status[~checker.are_free(candidates)] = COLLISION
    _, in_view = project_target(candidates, renderer.camera, p_WTarget)
    status[(status == KEPT) & ~in_view] = OUT_OF_VIEW
    todo = np.flatnonzero(status == KEPT)
    result = renderer.render(candidates[todo], p_WQuery=p_WTarget)
    occluded = result.query_on_robot | (
        result.query_zbuf_m < result.query_depth_m - config.occlusion_tolerance_m
    )
    status[todo[occluded]] = OCCLUDED
    sparse = np.array([len(i) < config.min_points for i in result.indices], dtype=bool)
    status[todo[~occluded & sparse]] = TOO_FEW_POINTS
    keep = ~occluded & ~sparse
    views = ViewSet(candidates=candidates, status=status, poses_WB=candidates[todo[keep]])
    if keep_indices:
        views.indices = [i for i, k in zip(result.indices, keep, strict=True) if k]
        views.pixels = [p for p, k in zip(result.pixels, keep, strict=True) if k]
    return views


# -- samples ----------------------------------------------------------------------------------


@dataclass
class Sample:
    """One training sample: `cloud` (num_points, 6) float32 xyz + rgb in [0, 1] in frame F,
    `label` (3,) float64 the label pose in F, `X_WF` (3,) float64 the pose of F in world
    (label_W = se2_compose(X_WF, label)), `X_WB_view` (3,) the viewpoint it was rendered from."""

    cloud: np.ndarray
    label: np.ndarray
    X_WF: np.ndarray
    X_WB_view: np.ndarray


def random_planar_transform(config: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """T = (x, y, θ): θ uniform in ±rotation_half_range_deg, (x, y) uniform in the disc of
    radius translation_radius_m."""
    theta = np.radians(rng.uniform(-config.rotation_half_range_deg, config.rotation_half_range_deg))
    r = config.translation_radius_m * np.sqrt(rng.uniform())
    a = rng.uniform(-np.pi, np.pi)
    return np.array([r * np.cos(a), r * np.sin(a), float(wrap_angle(theta))])


def make_sample(
    cloud_W: PointCloudXYZRGB,
    view_indices: np.ndarray,
    X_WB_view: np.ndarray,
    label_W: np.ndarray,
    config: AugmentConfig,
    rng: np.random.Generator,
    *,
    pixels: np.ndarray | None = None,
    camera: CameraModel | None = None,
) -> Sample:
    """The sample of one rendered view (see the module docstring, step 3); `pixels` and
    `camera` are needed only with `config.snap_to_pixel_rays`."""
    view_indices = np.asarray(view_indices, dtype=np.int64)
    if len(view_indices) == 0:
        raise ValueError("make_sample: the view holds no points")
    T = random_planar_transform(config, rng)
    X_FW = se2_compose(T, se2_inverse(X_WB_view))
    X_WF = se2_inverse(X_FW)
    # `take`, not `xyz[indices]`: the same rows, ~10x cheaper for a view's ~45k of S's ~500k
    # points (the loader's largest cost after rendering).
    xyz_W = cloud_W.xyz.take(view_indices, axis=0)
    if config.snap_to_pixel_rays:
        if pixels is None or camera is None:
            raise ValueError("make_sample: snap_to_pixel_rays needs the view's pixels and camera")
        X_WC = camera_poses_W(np.asarray(X_WB_view)[None], camera.X_BC)[0]
        xyz_W = snap_to_pixel_rays(xyz_W, pixels, X_WC, camera.intrinsics)
    rgb = cloud_W.rgb.take(view_indices, axis=0)
    if config.crop_radius_m is not None or config.crop_min_height_m is not None:
        keep = workspace_mask(xyz_W, X_WB_view, config.crop_radius_m, config.crop_min_height_m)
        keep = np.flatnonzero(keep)
        if len(keep) == 0:
            raise ValueError(
                f"make_sample: nothing of the view at {np.round(X_WB_view, 3).tolist()} lies "
                f"within the crop ({config.crop_radius_m} m, above {config.crop_min_height_m} m)"
            )
        xyz_W, rgb = xyz_W.take(keep, axis=0), rgb.take(keep, axis=0)
    xyz_F = se2_apply(X_FW, xyz_W).astype(np.float32)
    if config.voxel_m is not None:
        filtered = voxel_downsample(PointCloudXYZRGB(xyz_F, rgb), config.voxel_m)
        xyz_F, rgb = filtered.xyz, filtered.rgb
    n, k = config.num_points, len(xyz_F)
    if k >= n:
        pick = rng.choice(k, n, replace=False)
    else:
        pick = np.concatenate([rng.permutation(k), rng.integers(0, k, n - k)])
    cloud = np.empty((n, 6), dtype=np.float32)
    cloud[:, :3] = xyz_F.take(pick, axis=0)
    cloud[:, 3:] = rgb.take(pick, axis=0).astype(np.float32) / 255.0
    if config.position_noise_m > 0:
        noise = rng.standard_normal((n, 3), dtype=np.float32)
        noise *= np.float32(config.position_noise_m)
        cloud[:, :3] += noise
    if config.color_noise > 0:
        noise = rng.standard_normal((n, 3), dtype=np.float32)
        noise *= np.float32(config.color_noise)
        cloud[:, 3:] += noise
        np.clip(cloud[:, 3:], 0.0, 1.0, out=cloud[:, 3:])
    return Sample(
        cloud=cloud,
        label=se2_compose(X_FW, np.asarray(label_W, dtype=np.float64)),
        X_WF=X_WF,
        X_WB_view=np.asarray(X_WB_view, dtype=np.float64).copy(),
    )
