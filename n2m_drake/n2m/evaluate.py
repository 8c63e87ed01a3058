"""Held-out evaluation of an N2M checkpoint on rollouts it was not trained on.

    python -m n2m_drake.n2m.evaluate --checkpoint artifacts/checkpoints/pick.pt \\
        --data outputs/n2m_rollouts/pick_cnn --output artifacts/checkpoints/pick.eval.json

For every held-out successful rollout (the validation split stored next to the checkpoint in
``<checkpoint>.metrics.json`` by ``n2m.train --copy_to``, or ``--rollouts all``) and each of up
to ``--views`` of its kept augmentation viewpoints (`N2MDataset`, the checkpoint's augmentation
config, deterministic), the scene cloud S is rendered from that viewpoint and fed through the
full inference pipeline (`N2MInference`: filter → network → candidates → footprint), exactly
what the station's predictor does with a head-camera view. Reported per task:

- ``nll``: −log p of the rollout's own successful start pose under the predicted mixture;
- ``dist_nearest_success_m`` / ``yaw_to_nearest_success_deg``: from the chosen pose to the
  nearest successful start pose of *any* rollout of the directory, all poses expressed in their
  scene's task frame (origin at the target, x along the reference pose's heading), so scenes
  with different object placements are comparable;
- ``dist_label_m``: to the rollout's own successful pose;
- the same distances for two references: the viewpoint itself (no repositioning) and the task's
  reference pose (the demonstrations' pose; with several, the one nearest the rollout's own
  successful start);
- ``collision_free_fraction``, the inference time, the mixture weights (by decreasing weight)
  and, for K ≥ 2, the distance between the two heaviest modes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np

from n2m_drake.cli import UserError, check_output_file, positive_int, run_main
from n2m_drake.n2m.data.augment import AugmentConfig, se2_compose, se2_inverse
from n2m_drake.n2m.data.dataset import N2MDataset
from n2m_drake.n2m.data.render import RenderParams
from n2m_drake.n2m.data.rollouts import load_rollout, read_manifest
from n2m_drake.n2m.inference import N2MInference
from n2m_drake.n2m.model import load_checkpoint
from n2m_drake.perception.stitch import wrap_angle
from n2m_drake.runs import write_json


def task_frame(rollout) -> np.ndarray:
    """X_WT: the target's position with the reference pose's heading (planar)."""
    reference = np.asarray(rollout.metadata["X_WB_reference"], dtype=np.float64).reshape(-1, 3)
    return np.array([rollout.p_WTarget[0], rollout.p_WTarget[1], reference[0, 2]])


def in_task_frame(rollout, poses_W: np.ndarray) -> np.ndarray:
    return se2_compose(se2_inverse(task_frame(rollout)), np.asarray(poses_W, dtype=np.float64))


def nearest(poses_T: np.ndarray, successes_T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pose (n, 3): distance (m) to the nearest success (m, 3) and the yaw gap to it (deg)."""
    d = np.linalg.norm(poses_T[:, None, :2] - successes_T[None, :, :2], axis=-1)
    j = d.argmin(axis=1)
    yaw = np.abs(wrap_angle(poses_T[:, 2] - successes_T[j, 2]))
    return d[np.arange(len(d)), j], np.degrees(yaw)


def _augment_config(extra: dict) -> AugmentConfig:
    data = dict(extra.get("augment", {}))
    if not data:
        return AugmentConfig()
    data["render"] = RenderParams(**data["render"])
    return AugmentConfig(**data)


def evaluate(checkpoint: Path, data: Path, rollouts: str = "val", views: int = 10) -> dict:
    loaded = load_checkpoint(checkpoint)
    augment = _augment_config(loaded.extra)
    inference = N2MInference(loaded.model)
    manifest = read_manifest(data)
    successes = [e for e in manifest["rollouts"] if e["success"] and e.get("file")]
    loaded_successes = [load_rollout(data / e["file"]) for e in successes]
    all_success_T = np.stack([in_task_frame(r, r.X_WB[None])[0] for r in loaded_successes])
    dataset = N2MDataset(data, split="all", config=augment, lenient=True)
    if rollouts == "val":
        metrics_file = checkpoint.with_suffix(".metrics.json")
        if not metrics_file.is_file():
            raise UserError(
                f"{metrics_file} (the checkpoint's train/validation split) is missing; "
                "--rollouts all evaluates on every rollout"
            )
        held_out = set(json.loads(metrics_file.read_text())["val_rollouts"])
    else:
        held_out = set(dataset.rollout_indices)
    rows = []
    for r, rollout in enumerate(dataset.rollouts):
        if rollout.index not in held_out:
            continue
        poses = dataset.views[r].poses_WB
        pick = np.linspace(0, len(poses) - 1, min(views, len(poses))).round().astype(int)
        reference_W = np.asarray(rollout.metadata["X_WB_reference"], dtype=float).reshape(-1, 3)
        for k in np.unique(pick):
            view = poses[k]
            result = inference.predict(dataset.view_cloud(r, int(k)), view)
            chosen_T = in_task_frame(rollout, result.X_WB[None])
            view_T = in_task_frame(rollout, view[None])
            label_T = in_task_frame(rollout, rollout.X_WB[None])
            # With several reference poses (close_drawer), the one of the label's mode.
            refs_T = in_task_frame(rollout, reference_W)
            nearest_ref = int(np.argmin(np.linalg.norm(refs_T[:, :2] - label_T[:, :2], axis=1)))
            ref_T = refs_T[nearest_ref : nearest_ref + 1]
            row = {"rollout": rollout.index, "view": int(k)}
            row["nll"] = float(result.nll_W(rollout.X_WB[None], view)[0])
            for name, pose_T in (("n2m", chosen_T), ("view", view_T), ("reference", ref_T)):
                d, yaw = nearest(pose_T, all_success_T)
                row[f"{name}_dist_nearest_success_m"] = float(d[0])
                row[f"{name}_yaw_to_nearest_success_deg"] = float(yaw[0])
                row[f"{name}_dist_label_m"] = float(np.linalg.norm(pose_T[0, :2] - label_T[0, :2]))
            row["weights"] = [float(w) for w in result.weights]
            if len(result.means_W) > 1:  # how far apart the two best modes are (m)
                row["mode_separation_m"] = float(
                    np.linalg.norm(result.means_W[0, :2] - result.means_W[1, :2])
                )
            row["collision_free"] = bool(result.collision_free)
            row["inference_ms"] = result.timing_ms["total"]
            rows.append(row)
    if not rows:
        hint = "; --rollouts all evaluates on every rollout" if rollouts == "val" else ""
        raise UserError(
            f"no held-out rollouts with kept viewpoints in {data} (the checkpoint's "
            f"validation split: {sorted(held_out) or 'none'}){hint}"
        )

    def med(key):
        return float(statistics.median(row[key] for row in rows))

    summary = {
        "task": loaded.extra.get("task"),
        "checkpoint": str(checkpoint),
        "data": str(data),
        "held_out_rollouts": sorted(held_out),
        "num_predictions": len(rows),
        "nll_mean": float(np.mean([row["nll"] for row in rows])),
        "nll_median": med("nll"),
        "collision_free_fraction": float(np.mean([row["collision_free"] for row in rows])),
        "inference_ms_median": med("inference_ms"),
        "num_successful_rollouts": len(successes),
        "mode_weights_median": np.median([row["weights"] for row in rows], axis=0).tolist(),
    }
    if "mode_separation_m" in rows[0]:
        summary["mode_separation_m_median"] = med("mode_separation_m")
    for name in ("n2m", "view", "reference"):
        for key in ("dist_nearest_success_m", "yaw_to_nearest_success_deg", "dist_label_m"):
            summary[f"{name}_{key}_median"] = med(f"{name}_{key}")
    return {"summary": summary, "predictions": rows}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m n2m_drake.n2m.evaluate", description=__doc__)
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True, help="the rollout directory")
    parser.add_argument("--rollouts", choices=("val", "all"), default="val")
    parser.add_argument("--views", type=positive_int, default=10, help="viewpoints per rollout")
    parser.add_argument("--output", type=Path, required=True, help="JSON to write")
    args = parser.parse_args(argv)
    check_output_file(args.output)
    result = evaluate(args.checkpoint, args.data, args.rollouts, args.views)
    result["summary"]["command"] = "python -m n2m_drake.n2m.evaluate " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    write_json(args.output, result)
    print(json.dumps(result["summary"], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
