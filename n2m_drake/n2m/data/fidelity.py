"""How well an augmented view of S matches what the real head camera sees from the same pose.

``python -m n2m_drake.n2m.data.fidelity --views 20 --output fidelity.json`` builds the pick
scene, captures S at a collection start pose like the collection does, picks viewpoints with
the augmentation's own sampler and rejections, and for each one compares the rendered view of S
with the `RgbdSensor` capture at that pose (`Station.set_base_pose` + `Station.capture_cloud`):

- ``mean_nn_m``: mean distance from each synthetic point to its nearest real point;
- ``precision_2cm``: fraction of synthetic points within 2 cm of a real point;
- ``coverage_2cm``, ``coverage_5cm``: fraction of real points within 2 / 5 cm of a synthetic one;
- ``near_*``: the same for the points at most `NEAR_DEPTH_M` deep (where a pixel is ≤ 2 cm);
- ``snap_*``: the same with the synthetic points moved onto their pixels' centre rays;
- ``s_explained_2cm`` / ``_5cm``: fraction of real points with *any* point of S that close — an
  upper bound on coverage for any renderer of S (S lacks what the 4 captures never saw: the
  floor the robot stood on, surfaces far from the capture pose at < 1 point per 2 cm);
- ``render_recall_2cm`` / ``_5cm``: coverage among those S-explained real points — what the
  z-buffer itself loses.

Design §10's thresholds (median over ≥ 10 views): coverage@5 cm ≥ 0.90, coverage@2 cm ≥ 0.80,
precision@2 cm ≥ 0.90, mean NN ≤ 15 mm. Rendering a single capture from its own pose with the
plain z-buffer gives that capture back exactly (``self_consistency_exact``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from pykdtree.kdtree import KDTree

from n2m_drake.cli import run_main
from n2m_drake.n2m.data.augment import (
    AugmentConfig,
    sample_viewpoints,
    select_viewpoints,
)
from n2m_drake.n2m.data.capture import capture_scene
from n2m_drake.n2m.data.render import (
    RenderParams,
    SceneRenderer,
    camera_poses_W,
    snap_to_pixel_rays,
)
from n2m_drake.policies.rollout import StartPose, build_rollout
from n2m_drake.runs import write_json
from n2m_drake.tasks import make_task

NEAR_DEPTH_M = 2.0
THRESHOLDS = {
    "coverage_5cm": (">=", 0.90),
    "coverage_2cm": (">=", 0.80),
    "precision_2cm": (">=", 0.90),
    "mean_nn_m": ("<=", 0.015),
}


def cloud_match(synthetic_xyz: np.ndarray, real_xyz: np.ndarray) -> dict:
    """Nearest-neighbour agreement of two clouds in the same frame (see the module docstring)."""
    syn = np.ascontiguousarray(synthetic_xyz, dtype=np.float64).reshape(-1, 3)
    real = np.ascontiguousarray(real_xyz, dtype=np.float64).reshape(-1, 3)
    if len(syn) == 0 or len(real) == 0:
        raise ValueError(f"cloud_match: empty cloud (synthetic {len(syn)}, real {len(real)})")
    d_syn, _ = KDTree(real).query(syn, k=1)
    d_real, _ = KDTree(syn).query(real, k=1)
    return {
        "mean_nn_m": float(np.mean(d_syn)),
        "precision_2cm": float(np.mean(d_syn <= 0.02)),
        "coverage_2cm": float(np.mean(d_real <= 0.02)),
        "coverage_5cm": float(np.mean(d_real <= 0.05)),
        "num_synthetic": len(syn),
        "num_real": len(real),
    }


def _depth(X_CW: np.ndarray, xyz_W: np.ndarray) -> np.ndarray:
    return xyz_W @ X_CW[2, :3] + X_CW[2, 3]


def passes(summary: dict) -> bool:
    """Whether the medians meet design §10's thresholds."""
    for key, (op, value) in THRESHOLDS.items():
        v = summary[key]
        if (op == ">=" and not v >= value) or (op == "<=" and not v <= value):
            return False
    return True


def measure_fidelity(
    *,
    task_name: str = "pick",
    seed: int = 0,
    num_views: int = 20,
    max_distance_m: float | None = None,
    config: AugmentConfig | None = None,
    render: RenderParams | None = None,
) -> dict:
    """Captures S at a collection start pose and compares rendered and real views (see the
    module docstring); `max_distance_m` keeps only viewpoints that close to the capture pose."""
    config = config if config is not None else AugmentConfig()
    render = render if render is not None else config.render
    task = make_task(task_name)
    station, _, diagram = build_rollout(task, task.make_expert(None), seed)
    context = diagram.CreateDefaultContext()
    references = task.reference_poses(station, context)
    p_WTarget = task.target_position(station, context)
    X_WB0 = StartPose(region="collection").resolve(references, p_WTarget, seed)
    station.set_base_pose(context, X_WB0)
    scene = capture_scene(station, context, task)
    renderer = SceneRenderer(scene.cloud.xyz, scene.camera, render)
    rng = np.random.default_rng([seed, 7])
    candidates = sample_viewpoints(X_WB0, config, rng)
    if max_distance_m is not None:
        near = np.linalg.norm(candidates[:, :2] - X_WB0[:2], axis=1) <= max_distance_m
        candidates = candidates[near]
    views = select_viewpoints(renderer, scene.cloud.xyz, scene.p_WTarget, candidates, config)
    if len(views.poses_WB) < num_views:
        raise RuntimeError(f"only {len(views.poses_WB)} viewpoints kept, need {num_views}")
    s_tree = KDTree(scene.cloud.xyz.astype(np.float64))
    result = renderer.render(views.poses_WB[:num_views])
    per_view = []
    for k, pose in enumerate(views.poses_WB[:num_views]):
        station.set_base_pose(context, pose)
        real = station.capture_cloud(context).xyz.astype(np.float64)
        syn = scene.cloud.xyz[result.indices[k]].astype(np.float64)
        X_WC = camera_poses_W(pose[None], scene.camera.X_BC)[0]
        snapped = snap_to_pixel_rays(syn, result.pixels[k], X_WC, scene.camera.intrinsics)
        m = cloud_match(syn, real)
        m.update({f"snap_{key}": v for key, v in cloud_match(snapped, real).items()})
        X_CW = np.linalg.inv(X_WC)
        near_real = real[_depth(X_CW, real) <= NEAR_DEPTH_M]
        near_syn = syn[_depth(X_CW, syn) <= NEAR_DEPTH_M]
        m.update({f"near_{key}": v for key, v in cloud_match(near_syn, near_real).items()})
        d_s, _ = s_tree.query(real, k=1)
        d_syn, _ = KDTree(syn).query(real, k=1)
        for cm in (2, 5):
            explained = d_s <= cm / 100
            m[f"s_explained_{cm}cm"] = float(np.mean(explained))
            m[f"render_recall_{cm}cm"] = float(np.mean(d_syn[explained] <= cm / 100))
        m["distance_m"] = float(np.linalg.norm(pose[:2] - X_WB0[:2]))
        m["pose"] = [float(v) for v in pose]
        per_view.append(m)
    # Self-consistency: one capture rendered from its own pose is that capture.
    station.set_base_pose(context, X_WB0)
    capture = station.capture_cloud(context)
    plain = RenderParams(splat_radius_px=0)
    single = SceneRenderer(capture.xyz, scene.camera, plain).render(X_WB0[None])
    same = np.array_equal(np.sort(single.indices[0]), np.arange(len(capture)))
    kept = len(SceneRenderer(capture.xyz, scene.camera, render).render(X_WB0[None]).indices[0])
    keys = [k for k, v in per_view[0].items() if isinstance(v, float) and k != "distance_m"]
    summary = {k: float(np.median([m[k] for m in per_view])) for k in keys}
    summary.update({f"min_{k}": float(np.min([m[k] for m in per_view])) for k in THRESHOLDS})
    summary.update(
        num_views=len(per_view),
        max_distance_m=float(max(m["distance_m"] for m in per_view)),
        scene_points=len(scene.cloud),
        self_consistency_exact=bool(same),
        self_consistency_kept_fraction=kept / len(capture),
        status_counts=views.counts(),
    )
    summary["passes"] = passes(summary)
    return {"summary": summary, "per_view": per_view}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m n2m_drake.n2m.data.fidelity",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--task", default="pick")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--views", type=int, default=20)
    parser.add_argument("--max_distance_m", type=float, default=None)
    parser.add_argument("--output", type=Path, default=None, help="JSON file to write")
    args = parser.parse_args(argv)
    t = time.perf_counter()
    result = measure_fidelity(
        task_name=args.task,
        seed=args.seed,
        num_views=args.views,
        max_distance_m=args.max_distance_m,
    )
    result["summary"]["wall_time_s"] = time.perf_counter() - t
    print(json.dumps(result["summary"], indent=2))
    if args.output is not None:
        write_json(args.output, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
