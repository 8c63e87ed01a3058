"""Mobi-π-style policy-aware base-pose search: Bayesian optimization over (x, y, θ).

Search space: the task area (design §3: a 2 × 2 m square, ±30°) centred the task's
reference standoff in front of the target hint on the robot's side, each pose's yaw
measured from facing the target. scikit-optimize's ``Optimizer`` (extra-trees surrogate,
lower-confidence-bound acquisition) draws ``num_initial`` random poses, then
``num_iterations`` more in batches of ``batch_size``. Each batch costs one surrogate fit:
the batch is the ``batch_size`` lowest-LCB points of ``acq_samples`` random candidates,
kept apart in the normalized space (skopt's own ``ask(n_points)`` refits the surrogate
once per point of a batch with constant-liar values — 5–7× slower here).

Each candidate goes through the cascade (cheap tests first; a failure scores 0 — no
similarity — without rendering):

1. the base footprint is free in the occupancy grid of the observed cloud;
2. the target hint projects into the policy camera's image (``fov_margin_px`` inside);
3. score: the policy camera image rendered at the pose (``renderer``: in the simulator,
   :func:`make_station_renderer` renders the Drake scene exactly — our stand-in for the
   paper's 3D Gaussian splatting) against the policy's training observations (the first
   frame of each demo): patch-wise cosine similarity of standardized feature maps, mean of
   the top-k patches, best over the reference images. The optimizer minimizes −score.

Features: with ``checkpoint`` the learned policy's own conv encoder (its ``ConvStem``: a
12 × 12 grid of 64-d features at 96 px); otherwise :class:`PatchStatistics`, a fixed,
download-free descriptor (per 8 × 8 px cell: mean and spread of the colour, a
gradient-orientation histogram). Either way each channel is standardized with the
reference set's statistics before the cosine.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from n2m_drake.control.base import wrap_angle
from n2m_drake.paths import repo_path
from n2m_drake.predictors.base import Observation, PosePrediction
from n2m_drake.predictors.config import MobiPi
from n2m_drake.predictors.reach_targets import reach_targets, region_frame
from n2m_drake.predictors.simple import footprint_checker
from n2m_drake.tasks.regions import TASK_AREA, Region

# ``paper_budget: true``: 300 evaluations (50 random + 250 LCB), our stand-in for the
# paper's far larger search budget (hundreds of renders on a GPU).
PAPER_NUM_INITIAL = 50
PAPER_NUM_ITERATIONS = 250
# A candidate that fails the cascade scores 0 (no similarity): below every real view here
# (rendered views of the scene score 0.5–0.95), without the jump a worst-case value puts into
# the surrogate.
FAILED_COST = 0.0


# -- the policy camera --------------------------------------------------------------------


class PolicyCamera:
    """Pinhole model of the policy camera: pose X_BC in the base frame and intrinsics."""

    def __init__(self, X_BC: np.ndarray, fx, fy, cx, cy, width, height, z_near=0.1):
        self.X_BC = np.asarray(X_BC, dtype=np.float64)
        self.fx, self.fy, self.cx, self.cy = float(fx), float(fy), float(cx), float(cy)
        self.width, self.height, self.z_near = int(width), int(height), float(z_near)

    @classmethod
    def from_sensor(cls, sensor) -> PolicyCamera:
        """From the station's RgbdSensor (``station.policy_camera``; its parent is base_link)."""
        core = sensor.default_color_render_camera().core()
        i = core.intrinsics()
        X_BC = sensor.default_X_PB() @ core.sensor_pose_in_camera_body()
        near = core.clipping().near()
        return cls(X_BC.GetAsMatrix4(), i.focal_x(), i.focal_y(), i.center_x(), i.center_y(),
                   i.width(), i.height(), near)  # fmt: skip

    @classmethod
    def default(cls, config=None) -> PolicyCamera:
        """From the scenario's default policy CameraConfig and the base SDF's mount frame."""
        from pydrake.multibody.plant import MultibodyPlant

        from n2m_drake.models import make_parser
        from n2m_drake.scenario import RobotConfig, default_policy_camera

        config = config or default_policy_camera()
        plant = MultibodyPlant(0.0)
        make_parser(plant).AddModels(url=RobotConfig().base_model)
        plant.Finalize()
        parent = config.X_PB.base_frame.partition("::")[2]
        X_BP = plant.GetFrameByName(parent).GetFixedPoseInBodyFrame()
        color, _ = config.MakeCameras()
        core = color.core()
        X_BC = X_BP @ config.X_PB.GetDeterministicValue() @ core.sensor_pose_in_camera_body()
        i = core.intrinsics()
        return cls(X_BC.GetAsMatrix4(), i.focal_x(), i.focal_y(), i.center_x(), i.center_y(),
                   i.width(), i.height(), core.clipping().near())  # fmt: skip

    def project(self, X_WB: np.ndarray, p_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and depth (N,) of the world point p_W seen from each
        base pose (N, 3)."""
        X_WB = np.atleast_2d(X_WB)
        c, s = np.cos(X_WB[:, 2]), np.sin(X_WB[:, 2])
        d = np.asarray(p_W, dtype=np.float64) - np.column_stack([X_WB[:, :2], np.zeros(len(c))])
        p_B = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])
        p_C = (p_B - self.X_BC[:3, 3]) @ self.X_BC[:3, :3]
        z = p_C[:, 2]
        safe = np.where(z > 1e-6, z, 1e-6)
        uv = np.column_stack(
            [self.fx * p_C[:, 0] / safe + self.cx, self.fy * p_C[:, 1] / safe + self.cy]
        )
        return uv, z

    def sees(self, X_WB: np.ndarray, p_W: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """(N,) whether p_W projects into the image, ``margin_px`` inside its border."""
        uv, z = self.project(X_WB, p_W)
        return (
            (z > self.z_near)
            & (uv[:, 0] >= margin_px)
            & (uv[:, 0] <= self.width - margin_px)
            & (uv[:, 1] >= margin_px)
            & (uv[:, 1] <= self.height - margin_px)
        )


def make_station_renderer(station, context) -> Callable[[np.ndarray], np.ndarray]:
    """``render(X_WB) -> (H, W, 3) uint8``: the policy camera's image with the base at X_WB.

    Renders the Drake scene of ``context`` (a root context holding the station) on a scratch
    copy — the caller's context is untouched; the arm stays as it is there (home).
    """
    scratch = context.Clone()
    plant_context = station.plant.GetMyMutableContextFromRoot(scratch)
    station_context = station.diagram.GetMyContextFromRoot(scratch)
    port = station.diagram.GetOutputPort(f"{station.scenario.policy_camera.name}.rgb_image")

    def render(X_WB: np.ndarray) -> np.ndarray:
        station.plant.SetPositions(plant_context, station.base_instance, np.asarray(X_WB, float))
        return np.array(port.Eval(station_context).data[:, :, :3], copy=True)

    return render


# -- features -----------------------------------------------------------------------------


class PatchStatistics:
    """A fixed patch descriptor (no learning, no download): per ``cell_px`` square cell,
    mean and standard deviation of R, G, B and an 8-bin magnitude-weighted histogram of the
    grey gradient's orientation (mod π). (B, H, W, 3) uint8 → (B, cells, 14)."""

    name = "patch_statistics"

    def __init__(self, cell_px: int = 8, num_bins: int = 8):
        self.cell_px, self.num_bins = cell_px, num_bins

    def __call__(self, images: np.ndarray) -> np.ndarray:
        x = np.asarray(images, dtype=np.float32) / 255.0
        B, H, W, _ = x.shape
        k = self.cell_px
        h, w = H // k, W // k
        cells = x[:, : h * k, : w * k].reshape(B, h, k, w, k, 3)
        mean = cells.mean(axis=(2, 4))
        std = cells.std(axis=(2, 4))
        grey = x.mean(axis=3)
        gx = np.zeros_like(grey)
        gy = np.zeros_like(grey)
        gx[:, :, 1:-1] = grey[:, :, 2:] - grey[:, :, :-2]
        gy[:, 1:-1] = grey[:, 2:] - grey[:, :-2]
        magnitude = np.hypot(gx, gy)[:, : h * k, : w * k]
        angle = np.mod(np.arctan2(gy, gx), np.pi)[:, : h * k, : w * k]
        bins = np.minimum((angle / np.pi * self.num_bins).astype(np.int64), self.num_bins - 1)
        one_hot = np.eye(self.num_bins, dtype=np.float32)[bins] * magnitude[..., None]
        hist = one_hot.reshape(B, h, k, w, k, self.num_bins).sum(axis=(2, 4))
        features = np.concatenate([mean, std, hist], axis=-1)
        return features.reshape(B, h * w, -1)


class PolicyEncoderFeatures:
    """The learned policy's own conv encoder (``network.stem``) as a patch feature map:
    (B, H, W, 3) uint8 → (B, h·w, C)."""

    name = "policy_encoder"

    def __init__(self, checkpoint: str | Path):
        import torch

        from n2m_drake.policies.registry import load_policy

        self._torch = torch
        policy = load_policy(repo_path(checkpoint))  # CheckpointError names the file.
        self.stem = policy.network.stem.eval()
        self.image_size = policy.image_size
        self.checkpoint = str(checkpoint)

    def __call__(self, images: np.ndarray) -> np.ndarray:
        from n2m_drake.policies.learned import prepare_images

        with self._torch.inference_mode():
            x = prepare_images(np.asarray(images), self.image_size).float() / 255.0
            f = self.stem(x)
        return f.flatten(2).transpose(1, 2).contiguous().numpy()


def make_feature_extractor(config: MobiPi):
    return PolicyEncoderFeatures(config.checkpoint) if config.checkpoint else PatchStatistics()


class ReferenceSimilarity:
    """Patch-wise cosine similarity to reference feature maps (R, P, C): per reference, the
    mean of the top-k patch cosines (same patch location), then the best reference."""

    def __init__(self, reference_features: np.ndarray, top_k_fraction: float = 0.5):
        ref = np.asarray(reference_features, dtype=np.float32)
        if ref.ndim != 3 or len(ref) == 0:
            raise ValueError(f"reference features must be (R, P, C) with R > 0, got {ref.shape}")
        self.mean = ref.mean(axis=(0, 1))
        self.std = ref.std(axis=(0, 1)) + 1e-6
        self.ref = self._normalize(ref)
        self.k = max(1, int(round(top_k_fraction * ref.shape[1])))

    def _normalize(self, f: np.ndarray) -> np.ndarray:
        z = (f - self.mean) / self.std
        return z / np.maximum(np.linalg.norm(z, axis=-1, keepdims=True), 1e-6)

    def __call__(self, features: np.ndarray) -> np.ndarray:
        f = self._normalize(np.asarray(features, dtype=np.float32))
        if f.shape[1:] != self.ref.shape[1:]:
            raise ValueError(f"features {f.shape[1:]} do not match references {self.ref.shape[1:]}")
        cos = np.einsum("bpc,rpc->brp", f, self.ref)
        top = np.partition(cos, cos.shape[-1] - self.k, axis=-1)[..., -self.k :]
        return top.mean(axis=-1).max(axis=1)


def load_reference_images(demos: str | Path, num: int = 50) -> np.ndarray:
    """First frames (R, H, W, 3) of up to ``num`` successful demos, evenly spread."""
    from n2m_drake.policies.demos import load_demos

    episodes, _ = load_demos(repo_path(demos))
    if not episodes:
        raise ValueError(f"MobiPi.demos: no successful episodes in {demos}")
    pick = np.unique(np.linspace(0, len(episodes) - 1, min(num, len(episodes))).astype(int))
    return np.stack([episodes[i].images[0] for i in pick])


# -- the search ---------------------------------------------------------------------------


def _ask_batch(optimizer, n: int, rng: np.random.RandomState, num_candidates: int, kappa: float,
               min_separation: float = 0.1) -> list[list[float]]:  # fmt: skip
    """The n lowest-LCB of num_candidates random points, pairwise ≥ min_separation apart in
    the normalized space; random points while the optimizer is still initializing."""
    from skopt.acquisition import gaussian_lcb

    if optimizer._n_initial_points > 0 or not optimizer.models:
        return [list(map(float, x)) for x in optimizer.space.rvs(n_samples=n, random_state=rng)]
    X = np.asarray(optimizer.space.rvs(n_samples=num_candidates, random_state=rng))
    Xt = optimizer.space.transform(X)
    order = np.argsort(gaussian_lcb(Xt, optimizer.models[-1], kappa=kappa))
    chosen: list[int] = []
    for i in order:
        if all(np.linalg.norm(Xt[i] - Xt[j]) >= min_separation for j in chosen):
            chosen.append(int(i))
            if len(chosen) == n:
                break
    return [list(map(float, X[i])) for i in chosen]


class MobiPiPredictor:
    """Bayesian optimization of the base pose against the policy's training views (module
    docstring).

    Args:
        config: the ``!MobiPi`` config.
        task: task name (where the task area lies: the reference standoff).
        renderer: ``X_WB -> (H, W, 3) uint8`` policy-camera image (make_station_renderer).
        reference_features: precomputed (R, P, C) features of the training observations;
            else computed from ``config.demos``.
        score_fn: replaces render + features: ``poses (N, 3) -> scores (N,)`` (tests, or
            another scorer); the collision and view cascade still applies.
        camera: the policy camera model (default: the scenario's default policy camera).
    """

    name = "mobipi"

    def __init__(self, config: MobiPi | None = None, *, task: str = "pick", renderer=None,
                 reference_features=None, score_fn=None, camera: PolicyCamera | None = None,
                 region: Region = TASK_AREA):  # fmt: skip
        self.config = c = config or MobiPi()
        if min(c.num_initial, c.batch_size) < 1 or c.num_iterations < 0:
            raise ValueError("MobiPi: num_initial and batch_size must be >= 1, num_iterations >= 0")
        self.task, self.region = task, region
        self.camera = camera or PolicyCamera.default()
        self.score_fn = score_fn
        self.renderer = renderer
        self.features = None
        if score_fn is None:
            if renderer is None:
                raise ValueError(
                    "MobiPiPredictor needs renderer= (make_station_renderer(station, context)) "
                    "or score_fn="
                )
            self.features = make_feature_extractor(c)
            if reference_features is None:
                if not c.demos:
                    raise ValueError(
                        "MobiPi.demos: set the demo directory (the policy's training "
                        "observations) or pass reference_features="
                    )
                reference_features = self.features(load_reference_images(c.demos, c.num_references))
            self.similarity = ReferenceSimilarity(reference_features, c.top_k_fraction)

    @property
    def budget(self) -> tuple[int, int]:
        """(random initial evaluations, LCB evaluations)."""
        c = self.config
        if c.paper_budget:
            return PAPER_NUM_INITIAL, PAPER_NUM_ITERATIONS
        return c.num_initial, c.num_iterations

    def score_images(self, images: np.ndarray) -> np.ndarray:
        return self.similarity(self.features(images))

    def predict(self, observation: Observation) -> PosePrediction:
        from skopt import Optimizer
        from skopt.space import Real

        t0 = time.perf_counter()
        c = self.config
        if observation.p_WTarget is None:
            raise ValueError("MobiPiPredictor needs the target_hint input")
        p_T = np.asarray(observation.p_WTarget, dtype=np.float64)
        targets = reach_targets(self.task, p_T, None, observation.X_WB)
        centre, u, lateral = region_frame(p_T, targets.approach_W, targets.standoff_m)
        half = 0.5 * self.region.side_m
        yaw = np.radians(self.region.yaw_deg)
        checker = footprint_checker(observation.cloud)

        def to_pose(x) -> np.ndarray:
            a, b, dyaw = x
            xy = centre + a * u + b * lateral
            d = p_T[:2] - xy
            return np.array([xy[0], xy[1], float(wrap_angle(np.arctan2(d[1], d[0]) + dyaw))])

        num_initial, num_iterations = self.budget
        total = num_initial + num_iterations
        optimizer = Optimizer(
            [Real(-half, half), Real(-half, half), Real(-yaw, yaw)],
            base_estimator="ET",
            acq_func="LCB",
            acq_func_kwargs={"kappa": c.kappa},
            acq_optimizer="sampling",
            acq_optimizer_kwargs={"n_points": c.acq_samples},
            n_initial_points=num_initial,
            random_state=c.seed,
        )
        rng = np.random.RandomState(c.seed)
        poses, costs, stages = [], [], []
        timing = {"render_s": 0.0, "score_s": 0.0, "optimizer_s": 0.0}
        while len(costs) < total:
            t = time.perf_counter()
            xs = _ask_batch(optimizer, min(c.batch_size, total - len(costs)), rng,
                            c.acq_samples, c.kappa)  # fmt: skip
            timing["optimizer_s"] += time.perf_counter() - t
            batch = np.array([to_pose(x) for x in xs])
            cost = np.full(len(batch), FAILED_COST)
            stage = np.array(["collision"] * len(batch), dtype=object)
            free = checker.are_free(batch)
            visible = free & self.camera.sees(batch, p_T, c.fov_margin_px)
            stage[free & ~visible] = "out_of_view"
            if visible.any():
                cost[visible] = -self._score(batch[visible], timing)
                stage[visible] = "scored"
            poses.extend(batch)
            costs.extend(cost.tolist())
            stages.extend(stage.tolist())
            t = time.perf_counter()
            optimizer.tell(xs, cost.tolist())
            timing["optimizer_s"] += time.perf_counter() - t
        costs_arr, stages_arr = np.array(costs), np.array(stages)
        scored = np.flatnonzero(stages_arr == "scored")
        best = int(scored[np.argmin(costs_arr[scored])]) if scored.size else None
        diagnostics = {
            "task": self.task,
            "features": "score_fn" if self.score_fn is not None else self.features.name,
            "num_evaluations": len(costs),
            "num_initial": num_initial,
            "num_scored": int(scored.size),
            "num_collision": int((stages_arr == "collision").sum()),
            "num_out_of_view": int((stages_arr == "out_of_view").sum()),
            "best_score": float(-costs_arr[best]) if best is not None else None,
            "evaluations": {"poses": np.array(poses), "scores": -costs_arr, "stages": stages_arr},
            **timing,
        }
        return PosePrediction(
            poses[best].copy() if best is not None else None,
            best is not None,
            candidates_tried=len(costs),
            time_s=time.perf_counter() - t0,
            diagnostics=diagnostics,
        )

    def _score(self, poses: np.ndarray, timing: dict) -> np.ndarray:
        if self.score_fn is not None:
            t = time.perf_counter()
            scores = np.asarray(self.score_fn(poses), dtype=np.float64)
            timing["score_s"] += time.perf_counter() - t
            return scores
        t = time.perf_counter()
        images = np.stack([self.renderer(p) for p in poses])
        timing["render_s"] += time.perf_counter() - t
        t = time.perf_counter()
        scores = self.score_images(images).astype(np.float64)
        timing["score_s"] += time.perf_counter() - t
        return scores
