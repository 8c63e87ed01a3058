"""Micro-benchmark of the default N2M network (encoder + GMM head) on the CPU.

`bench_n2m_forward()` measures, for the default `ModelConfig()` on an 8192-point cloud:
- batch-1 inference latency (median / p90 ms) at the precision this CPU runs natively
  (`n2m_drake.cpu.precision`: bf16 autocast where AVX512-BF16/AMX exist, else fp32), the
  other precision beside it, and
  the grouping (FPS + kNN) time per cloud, which inference pays unless cached;
- training throughput (samples/s) at batch 32 at that precision: forward, fp32 loss,
  backward, AdamW.
Numbers on a shared machine are noisy (design §10: ±30 %); compare within one run.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from n2m_drake.cpu import native_bf16, precision
from n2m_drake.n2m.data.augment import (
    AugmentConfig,
    make_sample,
    sample_viewpoints,
    select_viewpoints,
)
from n2m_drake.n2m.data.capture import capture_scene
from n2m_drake.n2m.data.render import SceneRenderer
from n2m_drake.n2m.fitting import Batch, TrainConfig, fit
from n2m_drake.n2m.grouping import group_batch
from n2m_drake.n2m.inference import N2MInference
from n2m_drake.n2m.losses import LossConfig
from n2m_drake.n2m.model import ModelConfig, build_model
from n2m_drake.paths import repo_path
from n2m_drake.policies.rollout import build_rollout
from n2m_drake.predictors.bench import pick_scene, task_area_poses
from n2m_drake.tasks import make_task


def _times_ms(
    fn: Callable[[], object], repeats: int, warmup: int
) -> tuple[list[float], list[float]]:
    """Wall-clock and process-CPU milliseconds of each of `repeats` calls."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return wall, cpu


def _p90(values: list[float]) -> float:
    return float(np.percentile(values, 90))


def bench_n2m_forward(
    config: ModelConfig | None = None,
    num_points: int = 8192,
    repeats: int = 50,
    train_steps: int = 8,
    train_batch: int = 32,
    num_threads: int = 1,
    seed: int = 0,
) -> dict:
    """Latency and throughput of `config` (default: `ModelConfig()`); returns a JSON-able dict.

    Keys: `precision` (chosen for this CPU), `forward_ms_median`, `forward_ms_p90` (batch 1,
    that precision, wall clock),
    `forward_cpu_ms_median` (process CPU time of the same calls: with one thread, what an
    idle core would take, a steadier figure on a shared machine), `forward_bf16_ms_median`,
    `forward_fp32_ms_median`, `grouping_ms_median`, `train_samples_per_s` (batch
    `train_batch`, that precision, median step),
    `train_samples_per_cpu_s`, and the settings used. Sets torch's thread count to
    `num_threads` for the run (1 by default, as in the per-process predictor workers of
    design §10) and restores it.
    """
    config = config or ModelConfig()
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        rng = np.random.default_rng(seed)
        clouds = [
            np.concatenate(
                [
                    rng.uniform([0, -1.5, 0], [3, 1.5, 1.5], (num_points, 3)),
                    rng.random((num_points, 3)),
                ],
                axis=1,
            ).astype(np.float32)
            for _ in range(train_batch)
        ]
        model = build_model(config, seed=seed).eval()
        levels = model.grouping_levels()
        points = torch.from_numpy(np.stack(clouds))
        groups = group_batch(clouds, levels).to_torch()
        one = points[:1]
        one_groups = groups.index(slice(0, 1))

        def forward(bf16: bool) -> Callable[[], object]:
            def run() -> object:
                with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16, enabled=bf16):
                    return model(one, one_groups).means

            return run

        bf16 = native_bf16()
        fwd, fwd_cpu = _times_ms(forward(bf16), repeats, warmup=5)
        other, _ = _times_ms(forward(not bf16), max(10, repeats // 2), warmup=3)
        fwd16, fwd32 = (fwd, other) if bf16 else (other, fwd)
        grouping, _ = _times_ms(lambda: group_batch(clouds[:1], levels), repeats, warmup=3)

        poses = torch.from_numpy(rng.normal(0, 0.5, (train_batch, 3)).astype(np.float32))
        batch = Batch(points=points, groups=groups, poses=poses)
        train_cfg = TrainConfig(max_steps=train_steps + 2, warmup_steps=1)
        fit(model, [batch] * 2, LossConfig(), train_cfg)  # warm-up steps, not timed
        c0 = time.process_time()
        result = fit(model, [batch] * train_steps, LossConfig(), train_cfg)
        train_cpu_s = (time.process_time() - c0) / max(1, result.steps)
        step_s = statistics.median(h["step_s"] for h in result.history)
        return {
            "precision": precision(),
            "forward_ms_median": statistics.median(fwd),
            "forward_ms_p90": _p90(fwd),
            "forward_cpu_ms_median": statistics.median(fwd_cpu),
            "forward_bf16_ms_median": statistics.median(fwd16),
            "forward_fp32_ms_median": statistics.median(fwd32),
            "grouping_ms_median": statistics.median(grouping),
            "train_samples_per_s": train_batch / step_s,
            "train_samples_per_cpu_s": train_batch / train_cpu_s,
            "train_batch": train_batch,
            "num_points": num_points,
            "num_threads": num_threads,
            "model_config": config.to_dict(),
            "num_parameters": sum(p.numel() for p in model.parameters()),
        }
    finally:
        torch.set_num_threads(previous_threads)


DEFAULT_CHECKPOINT = "artifacts/checkpoints/pick.pt"


def bench_n2m_inference(
    checkpoint: str | None = DEFAULT_CHECKPOINT,
    repeats: int = 200,
    num_threads: int = 1,
    seeds: tuple[int, ...] = (0, 1),
    poses_per_scene: int = 2,
) -> dict:
    """End-to-end N2M inference on head-camera clouds of pick scenes (design §9: ≤ 15 ms).

    The clouds are single head-camera captures (what the station's predictor port carries)
    at task-area poses of seeded pick scenes; each of `repeats` predictions cycles through
    them. Keys: `inference_ms_median` / `_p90` (total, wall clock), `inference_cpu_ms_median`
    (process CPU time of the same calls, steadier on a shared machine), and
    `<stage>_ms_median` for the stages
    filter, forward (grouping + network), sampling, footprint (the network runs on
    `InferenceConfig.num_threads` threads, one, whatever the process's setting; `num_threads`
    sets the process's torch setting for the rest); `checkpoint` (None: an untrained
    default model, same cost), `collision_free_fraction`, `num_points_in_median`.
    """
    path = repo_path(checkpoint) if checkpoint else None
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        if path is not None and path.is_file():
            inference = N2MInference.from_checkpoint(path)
        else:
            inference, checkpoint = N2MInference(build_model(ModelConfig())), None
        observations = []
        for seed in seeds:
            _, station, context, reference, p_target = pick_scene(seed)
            for nav in task_area_poses(reference, p_target, seed, poses_per_scene):
                station.set_base_pose(context, nav)
                observations.append((station.capture_cloud(context), np.asarray(nav)))
        inference.predict(*observations[0])  # warm-up
        results, cpu_ms = [], []
        for i in range(repeats):
            c0 = time.process_time()
            results.append(inference.predict(*observations[i % len(observations)]))
            cpu_ms.append((time.process_time() - c0) * 1e3)
        out = {
            "inference_ms_median": statistics.median(r.timing_ms["total"] for r in results),
            "inference_ms_p90": _p90([r.timing_ms["total"] for r in results]),
            "inference_cpu_ms_median": statistics.median(cpu_ms),
        }
        for stage in ("filter", "forward", "sampling", "footprint"):
            out[f"{stage}_ms_median"] = statistics.median(r.timing_ms[stage] for r in results)
        out.update(
            precision="bf16" if inference.config.bf16 else "fp32",
            checkpoint=checkpoint,
            repeats=repeats,
            num_threads=num_threads,
            num_observations=len(observations),
            num_points_in_median=statistics.median(len(o[0]) for o in observations),
            collision_free_fraction=float(np.mean([r.collision_free for r in results])),
        )
        return out
    finally:
        torch.set_num_threads(previous_threads)


def bench_augment(seed: int = 0, repeats: int = 3) -> dict:
    """Times viewpoint augmentation of one pick scene (design §9 target: 300 views ≤ 1 s).

    `views300_s`: render S from 300 viewpoints (z-buffer + splat depth test, no rejection),
    the best of `repeats` wall times; `select300_s`: the whole selection of 300 candidates
    (footprint, field of view, render, occlusion); `sample_ms`: one `make_sample`.
    """
    task = make_task("pick")
    station, _, diagram = build_rollout(task, task.make_expert(None), seed)
    context = diagram.CreateDefaultContext()
    label = task.reference_poses(station, context)[0]
    station.set_base_pose(context, label)
    scene = capture_scene(station, context, task)
    config = AugmentConfig()
    rng = np.random.default_rng(seed)
    poses = sample_viewpoints(label, config, rng)
    t = time.perf_counter()
    renderer = SceneRenderer(scene.cloud.xyz, scene.camera, config.render)
    prepare_s = time.perf_counter() - t
    render_wall, render_cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        result = renderer.render(poses)
        render_wall.append(time.perf_counter() - t)
        render_cpu.append(time.process_time() - c)
    select_wall = []
    for _ in range(repeats):
        t = time.perf_counter()
        views = select_viewpoints(renderer, scene.cloud.xyz, scene.p_WTarget, poses, config)
        select_wall.append(time.perf_counter() - t)
    t = time.perf_counter()
    num_samples = min(20, len(views.poses_WB))
    for k in range(num_samples):
        make_sample(scene.cloud, views.indices[k], views.poses_WB[k], label, config, rng)
    sample_ms = 1e3 * (time.perf_counter() - t) / max(1, num_samples)
    return {
        "views300_s": min(render_wall),
        "views300_median_s": float(np.median(render_wall)),
        "views300_cpu_s": min(render_cpu),
        "prepare_s": prepare_s,
        "select300_s": min(select_wall),
        "kept_of_300": len(views.poses_WB),
        "scene_points": len(scene.cloud),
        "mean_view_points": float(np.mean([len(i) for i in result.indices])),
        "sample_ms": sample_ms,
        **{f"rejected_{k}": v for k, v in views.counts().items() if k != "kept"},
    }
