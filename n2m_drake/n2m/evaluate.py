"""Held-out evaluation of an N2M checkpoint on what the robot sees at run time.

    python -m n2m_drake.n2m.evaluate --checkpoint artifacts/checkpoints/pick.pt \\
        --data outputs/n2m_rollouts/pick --output artifacts/checkpoints/pick.eval.json

For every held-out successful rollout (the validation split stored next to the checkpoint in
``<checkpoint>.metrics.json`` by ``n2m.train --copy_to``; ``--rollouts unseen``: those the
checkpoint neither trained nor validated on; ``--rollouts all``: every one) the rollout's
own scene is rebuilt (its seed fixes the layout and the task state) and the robot stands at
``--views`` seeded navigation end poses (task area around the reference of the label's mode,
robot free, the target seen by the head camera: `policies.rollout.task_area_poses`). At each,
the **real head-camera capture** goes through the full inference pipeline (`N2MInference`:
filter → network → candidates → footprint), exactly what the predictor does in the sequence.
Beside it, labelled ``rendered_*``, the same pose's view re-rendered from the stitched cloud S
(the training input), and their discrepancy ``render_gap_*`` (the augmentation's domain gap).
Reported:

- ``nll``: −log p of the rollout's own successful start pose under the predicted mixture;
- ``n2m_dist_nearest_success_m`` / ``_yaw_to_nearest_success_deg``: from the chosen pose to the
  nearest successful start pose of *any* rollout of the directory, all poses expressed in their
  scene's task frame (origin at the target, x along the reference pose's heading), so scenes
  with different object placements are comparable;
- ``n2m_dist_label_m`` / ``_yaw_to_label_deg``: to the rollout's own successful pose; the same
  for the task's reference pose (``reference_*``, the demonstrations' pose of the label's mode);
- ``capture_shift_prediction_m_median``: how far the predicted world pose moves when the same
  scene is captured 0.3 m to either side of each navigation pose (the capture-pose leak
  check: a model that reads where the cloud was taken from moves with it; sides the robot
  cannot stand at or does not see the target from are left out);
  ``rendered_capture_shift_prediction_m_median``: the same moves between views re-rendered
  from S at both poses (the training input): about the real figure when the network is no
  more consistent across the views it was trained on, far below it when what moves the
  prediction is the real camera's difference from the rendering;
  ``capture_shift_prediction_m_median_ci95``: a seeded bootstrap 95 % interval of that median,
  resampling held-out rollouts (their pairs share a scene) (``capture_shift_prediction_m``,
  ``_along_offset_m``, ``_sigma_m``, ``_rollout``: every pair's move, its signed part along
  the offset, the unshifted prediction's σ and the rollout, in the same order);
  ``capture_shift_along_offset_m_mean``: the signed part of those moves along the capture
  offset (a model that follows the capture gives up to +0.3 m, none ≈ 0);
  ``capture_shift_mode_switch_fraction``: the pairs whose chosen pose changed mode (nearest
  reference; a two-mode task may turn to the other, an equally good pose, which moves it
  ~0.6 m but is no leak) and ``_along_offset_m_mean_same_mode`` the signed mean without them;
  and ``capture_shift_in_sigmas_median``: each move in units of the first prediction's position
  spread (``mode_sigma_m``: √(tr Σ_xy / 2) of the mode nearest the chosen pose); a broad
  preference (a policy that succeeds over a wide region) leaves the mode loosely pinned, and
  its moves are then a small fraction of σ;
- the same moves measured against the mode's own shape: a preference can be a ridge (long
  along one axis, narrow across it: ``mode_sigma_major_m`` / ``_minor_m``, the square roots of
  Σ_xy's eigenvalues), along which a move costs the policy little. ``*_mahalanobis_median``
  is a move's Mahalanobis length under the mode's world-frame Σ_xy, ``*_across_m_median`` its
  part along the narrow axis, for both the capture shift and the render gap;
- ``collision_free_fraction``, the inference time, the mixture weights (by decreasing weight),
  the modes chosen (``chosen_mode_counts``, nearest reference) and, for K ≥ 2, the distance
  between the two heaviest modes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from n2m_drake.cli import UserError, check_output_file, positive_int, run_main
from n2m_drake.cpu import cpu_info
from n2m_drake.n2m.capture_shift import capture_shift_summary, capture_shifts
from n2m_drake.n2m.data.augment import AugmentConfig
from n2m_drake.n2m.data.render import RenderParams, SceneRenderer
from n2m_drake.n2m.data.rollouts import load_rollout, read_manifest
from n2m_drake.n2m.ensemble import load_ensemble
from n2m_drake.n2m.inference import DRAW_ORDERS, InferenceConfig, N2MInference
from n2m_drake.n2m.pose_metrics import (
    gap,
    in_task_frame,
    mode_covariance_W,
    move_in_spread,
    nearest_reference,
    pose_errors,
    spread,
)
from n2m_drake.policies.rollout import (
    build_rollout,
    place_robot,
    task_area_poses,
)
from n2m_drake.runs import write_json
from n2m_drake.tasks import make_task


def _augment_config(extra: dict) -> AugmentConfig:
    data = dict(extra.get("augment", {}))
    if not data:
        return AugmentConfig()
    data["render"] = RenderParams(**data["render"])
    return AugmentConfig(**data)


EVAL_STREAM = 41


def _label_mode(rollout, reference_W: np.ndarray) -> int:
    return nearest_reference(reference_W, rollout.X_WB)


def _split(checkpoint: Path) -> dict:
    """The train/validation split `n2m.train --copy_to` stored beside `checkpoint`."""
    metrics_file = checkpoint.with_suffix(".metrics.json")
    if not metrics_file.is_file():
        raise UserError(
            f"{metrics_file} (the checkpoint's train/validation split) is missing; "
            "--rollouts all evaluates on every rollout"
        )
    return json.loads(metrics_file.read_text())


def _trained_on(checkpoint: Path) -> str | None:
    """The rollout directory `checkpoint` trained on, as its ``.config.json`` names it."""
    config_file = checkpoint.with_suffix(".config.json")
    if not config_file.is_file():
        return None
    return json.loads(config_file.read_text()).get("data")


def _check_shared_validation(checkpoint: Path, ensemble: Sequence[Path], held_out: set) -> None:
    """An ensemble is judged on `checkpoint`'s validation split only where every other member
    trained on the same rollout directory and on none of those rollouts (e.g. students of one
    split); otherwise a member may have trained on the judged scenes."""
    data = _trained_on(checkpoint)
    for member in ensemble:
        trained = set(_split(member)["train_rollouts"])
        if data is None or _trained_on(member) != data or trained & held_out:
            raise UserError(
                f"--rollouts val with --ensemble: {member} did not train on {checkpoint}'s "
                f"rollout directory ({data}) without its validation split, so it may have "
                "trained on the judged scenes; use --rollouts unseen or all"
            )


def evaluate(
    checkpoint: Path,
    data: Path,
    rollouts: str = "val",
    views: int = 10,
    seed: int = 0,
    num_draws: int = 1,
    num_frames: int = 1,
    frame_radius_m: float = InferenceConfig.frame_radius_m,
    frame_yaw_deg: float = InferenceConfig.frame_yaw_deg,
    ensemble: Sequence[Path] = (),
    draw_order: str = InferenceConfig.draw_order,
) -> dict:
    """Held-out metrics from real head-camera captures at navigation poses, with the
    re-rendered input at the same poses beside them (see the module docstring). `ensemble`:
    checkpoints run beside `checkpoint` on the same draws, all mixtures averaged (the
    augmentation and settings are `checkpoint`'s; ``unseen`` leaves out the rollouts any of
    them trained or validated on, ``val`` is `checkpoint`'s validation split, refused unless
    every member trained on its rollout directory without those rollouts)."""
    if ensemble and rollouts == "val":  # before any work
        _check_shared_validation(checkpoint, ensemble, set(_split(checkpoint)["val_rollouts"]))
    try:
        members = load_ensemble([checkpoint, *ensemble])
    except ValueError as e:
        raise UserError(str(e)) from None
    loaded = members[0]
    augment = _augment_config(loaded.extra)
    inference = N2MInference(
        [member.model for member in members],
        InferenceConfig.for_checkpoint(
            loaded.extra,
            num_draws=num_draws,
            num_frames=num_frames,
            frame_radius_m=frame_radius_m,
            frame_yaw_deg=frame_yaw_deg,
            draw_order=draw_order,
        ),
    )
    manifest = read_manifest(data)
    successes = [e for e in manifest["rollouts"] if e["success"] and e.get("file")]
    loaded_successes = [load_rollout(data / e["file"]) for e in successes]
    all_success_T = np.stack([in_task_frame(r, r.X_WB[None])[0] for r in loaded_successes])
    if rollouts in ("val", "unseen"):
        judged = (checkpoint, *ensemble) if rollouts == "unseen" else (checkpoint,)
        splits = [_split(path) for path in judged]
        if rollouts == "val":
            held_out = set(splits[0]["val_rollouts"])
        else:  # the directory's rollouts that no run trained or validated on
            used = {i for split in splits for i in split["train_rollouts"] + split["val_rollouts"]}
            held_out = {r.index for r in loaded_successes} - used
    else:
        held_out = {r.index for r in loaded_successes}
    if not held_out & {r.index for r in loaded_successes}:
        hint = "; --rollouts all evaluates on every rollout" if rollouts != "all" else ""
        raise UserError(
            f"no held-out successful rollouts in {data} (the checkpoint's "
            f"validation split: {sorted(held_out) or 'none'}){hint}"
        )
    task = make_task(manifest["task"])
    rows, pairs = [], []
    for rollout in loaded_successes:
        if rollout.index not in held_out:
            continue
        reference_W = np.asarray(rollout.metadata["X_WB_reference"], dtype=float).reshape(-1, 3)
        # The rollout's own scene (same seed and layout: scene and task state), the robot at
        # navigation poses around the reference of the label's mode, as the sequence brings it.
        station, _, diagram = build_rollout(
            task,
            task.make_expert(None),
            rollout.seed,
            layout=rollout.metadata.get("layout"),
            overrides=rollout.metadata.get("scene_overrides"),
        )
        context = diagram.CreateDefaultContext()
        place_robot(task, station, context, rollout.X_WB, rollout.seed)
        rng = np.random.default_rng([seed, rollout.seed, EVAL_STREAM])
        navs = task_area_poses(
            task, station, context, rng, views, _label_mode(rollout, reference_W), rollout.seed
        )
        renderer = SceneRenderer(rollout.cloud.xyz, rollout.camera, augment.render)

        def render_predict(X_WB, cloud=rollout.cloud, renderer=renderer):
            """The prediction from the view of S re-rendered at X_WB (the training input)."""
            return inference.predict(cloud.select(renderer.render(X_WB[None]).indices[0]), X_WB)

        p_WTarget = task.target_position(station, context)
        for k, nav in enumerate(navs):
            place_robot(task, station, context, nav, rollout.seed)
            real = inference.predict(station.capture_cloud(context), nav)
            rendered = render_predict(nav)
            row = {"rollout": rollout.index, "view": k, "navigation_pose": nav.tolist()}
            row["nll"] = float(real.nll_W(rollout.X_WB[None], nav)[0])
            row.update(pose_errors(rollout, real.X_WB, all_success_T, reference_W))
            row["rendered_nll"] = float(rendered.nll_W(rollout.X_WB[None], nav)[0])
            row.update(
                {
                    f"rendered_{key}": value
                    for key, value in pose_errors(
                        rollout, rendered.X_WB, all_success_T, reference_W
                    ).items()
                    if key.startswith("n2m_")
                }
            )
            row["render_gap_m"], row["render_gap_deg"] = gap(real.X_WB, rendered.X_WB)
            covariance_W = mode_covariance_W(real, nav)
            row["render_gap_mahalanobis"], row["render_gap_across_m"] = move_in_spread(
                rendered.X_WB[:2] - real.X_WB[:2], covariance_W
            )
            row["weights"] = [float(w) for w in real.weights]
            if len(real.means_W) > 1:  # how far apart the two best modes are (m)
                row["mode_separation_m"] = float(
                    np.linalg.norm(real.means_W[0, :2] - real.means_W[1, :2])
                )
            row["chosen_mode"] = nearest_reference(reference_W, real.X_WB)
            row["collision_free"] = bool(real.collision_free)
            row.update(spread(covariance_W))
            row["inference_ms"] = real.timing_ms["total"]
            rows.append(row)
            moves = capture_shifts(
                task, station, context, inference, nav, real, p_WTarget, rollout.seed,
                reference_W, (render_predict, rendered),
            )  # fmt: skip
            for move in moves:
                pairs.append(move | {"sigma_m": row["mode_sigma_m"], "rollout": rollout.index})

    def med(key):
        return float(statistics.median(row[key] for row in rows))

    summary = {
        "task": loaded.extra.get("task"),
        "checkpoint": str(checkpoint),
        "data": str(data),
        "data_commands": manifest.get("commands", []),  # how --data was collected
        "cpu": cpu_info(),  # inference_ms_median was measured on it
        "input": "real head-camera captures at navigation poses (rendered_*: S re-rendered "
        "at the same poses, the training input)",
        "rollouts": rollouts,
        "held_out_rollouts": sorted(held_out),
        "num_predictions": len(rows),
        "nll_mean": float(np.mean([row["nll"] for row in rows])),
        "nll_median": med("nll"),
        "rendered_nll_mean": float(np.mean([row["rendered_nll"] for row in rows])),
        "render_gap_m_median": med("render_gap_m"),
        "render_gap_deg_median": med("render_gap_deg"),
        **capture_shift_summary(pairs),
        "render_gap_mahalanobis_median": med("render_gap_mahalanobis"),
        "render_gap_across_m_median": med("render_gap_across_m"),
        "mode_sigma_m_median": med("mode_sigma_m"),
        "mode_sigma_minor_m_median": med("mode_sigma_minor_m"),
        "mode_sigma_major_m_median": med("mode_sigma_major_m"),
        "views": views,
        "seed": seed,
        "num_draws": num_draws,
        "draw_order": draw_order,
        "ensemble": [str(path) for path in ensemble],
        "num_frames": num_frames,
        "frame_radius_m": frame_radius_m,
        "frame_yaw_deg": frame_yaw_deg,
        "collision_free_fraction": float(np.mean([row["collision_free"] for row in rows])),
        "inference_ms_median": med("inference_ms"),
        "num_successful_rollouts": len(successes),
        "mode_weights_median": np.median([row["weights"] for row in rows], axis=0).tolist(),
        "chosen_mode_counts": np.bincount(
            [row["chosen_mode"] for row in rows], minlength=task.num_modes
        ).tolist(),
    }
    if "mode_separation_m" in rows[0]:
        summary["mode_separation_m_median"] = med("mode_separation_m")
    for key in (
        "dist_nearest_success_m",
        "yaw_to_nearest_success_deg",
        "dist_label_m",
        "yaw_to_label_deg",
    ):
        summary[f"n2m_{key}_median"] = med(f"n2m_{key}")
        summary[f"rendered_n2m_{key}_median"] = med(f"rendered_n2m_{key}")
        summary[f"reference_{key}_median"] = med(f"reference_{key}")
    return {"summary": summary, "predictions": rows}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m n2m_drake.n2m.evaluate", description=__doc__)
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True, help="the rollout directory")
    parser.add_argument(
        "--rollouts", choices=("val", "all", "unseen"), default="val",
        help="which successful rollouts of --data: the checkpoint's validation split, all, or "
        "those it neither trained nor validated on (e.g. a data-efficiency run's checkpoint "
        "judged on the rest of the collection)",
    )  # fmt: skip
    parser.add_argument(
        "--views", type=positive_int, default=10, help="navigation poses per rollout"
    )
    parser.add_argument("--seed", type=int, default=0, help="seeds the navigation poses")
    parser.add_argument(
        "--num_draws", type=positive_int, default=1,
        help="point draws per capture, their mixtures averaged (InferenceConfig.num_draws)",
    )  # fmt: skip
    parser.add_argument(
        "--num_frames", type=positive_int, default=1,
        help="the draws also expressed in displaced base frames, predictions mapped back and "
        "averaged (InferenceConfig.num_frames)",
    )  # fmt: skip
    parser.add_argument(
        "--frame_radius_m", type=float, default=InferenceConfig.frame_radius_m,
        help="the displaced frames' distance from the base (InferenceConfig.frame_radius_m)",
    )  # fmt: skip
    parser.add_argument(
        "--frame_yaw_deg", type=float, default=InferenceConfig.frame_yaw_deg,
        help="the displaced frames' yaw, alternately ± (InferenceConfig.frame_yaw_deg)",
    )  # fmt: skip
    parser.add_argument(
        "--ensemble", type=Path, nargs="+", default=[],
        help="more checkpoints run beside --checkpoint on the same draws, all mixtures averaged",
    )  # fmt: skip
    parser.add_argument(
        "--draw_order", choices=DRAW_ORDERS, default=InferenceConfig.draw_order,
        help="how the voxels fed to the network are drawn (InferenceConfig.draw_order)",
    )  # fmt: skip
    parser.add_argument("--output", type=Path, required=True, help="JSON to write")
    args = parser.parse_args(argv)
    check_output_file(args.output)
    result = evaluate(
        args.checkpoint,
        args.data,
        args.rollouts,
        args.views,
        args.seed,
        args.num_draws,
        args.num_frames,
        args.frame_radius_m,
        args.frame_yaw_deg,
        args.ensemble,
        args.draw_order,
    )
    result["summary"]["command"] = "python -m n2m_drake.n2m.evaluate " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    write_json(args.output, result)
    print(json.dumps(result["summary"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
