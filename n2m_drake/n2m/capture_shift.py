"""The capture-pose check of `n2m.evaluate`: the same scene captured `SHIFT_M` to either side
of a navigation pose should give (nearly) the same world pose.

`capture_shifts` makes the check at one navigation pose (real head-camera captures, and the
views re-rendered from the stitched cloud S at the same poses beside them);
`capture_shift_summary` reduces every pair's record to the ``capture_shift_*`` figures that
`n2m.evaluate`'s module docstring describes.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from n2m_drake.n2m.inference import InferenceResult
from n2m_drake.n2m.pose_metrics import (
    gap,
    median_ci95,
    mode_covariance_W,
    move_in_spread,
    nearest_reference,
)
from n2m_drake.policies.rollout import place_robot, start_in_collision
from n2m_drake.tasks.regions import offset_pose

SHIFT_M = 0.3


def capture_shifts(
    task,
    station,
    context,
    inference,
    nav: np.ndarray,
    base: InferenceResult,
    p_WTarget: np.ndarray,
    seed: int,
    reference_W: np.ndarray,
    rendered: tuple[Callable[[np.ndarray], InferenceResult], InferenceResult],
) -> list[dict]:
    """The check at one navigation pose `nav`, whose prediction is `base`: per side (one the
    robot cannot stand at, or from which the camera does not see the target, is left out)
    the move (m), measured against `base`'s mode (`move_in_spread`), its signed part along
    the offset (a leak follows it) and whether the chosen pose stayed at the same
    reference's mode (a task with two modes may switch to the other, as good a pose, which
    is no leak). `rendered` = (pose → the prediction from the view re-rendered from S there,
    that prediction at `nav`): the same move on the training input, ``rendered_move_m`` (a
    network consistent across the views it was trained on but not across real ones moves
    only in ``move_m``). Leaves the robot at the last side tried (the task state reset as
    trial `seed`'s, as at `nav`)."""
    render_predict, rendered_base = rendered
    base_covariance_W = mode_covariance_W(base, nav)
    out = []
    for side in (-1.0, 1.0):
        moved = offset_pose(nav, 0.0, side * SHIFT_M)
        place_robot(task, station, context, moved, seed)
        if (
            start_in_collision(station, context) is not None
            or station.target_visibility(context, p_WTarget) is not None
        ):
            continue
        shifted = inference.predict(station.capture_cloud(context), moved)
        move_W = shifted.X_WB[:2] - base.X_WB[:2]
        out.append(
            {
                "move_m": gap(shifted.X_WB, base.X_WB)[0],
                "rendered_move_m": gap(render_predict(moved).X_WB, rendered_base.X_WB)[0],
                "spread": move_in_spread(move_W, base_covariance_W),
                "along_offset_m": float(np.dot(move_W, (moved[:2] - nav[:2]) / SHIFT_M)),
                "same_mode": nearest_reference(reference_W, shifted.X_WB)
                == nearest_reference(reference_W, base.X_WB),
            }
        )
    return out


def capture_shift_summary(pairs: list[dict]) -> dict:
    """The ``capture_shift_*`` figures of every pair's record (a `capture_shifts` entry with
    ``sigma_m``, the unshifted prediction's σ, and ``rollout`` added)."""

    def column(key):
        return [pair[key] for pair in pairs]

    shifts, follows, same_modes = column("move_m"), column("along_offset_m"), column("same_mode")
    sigmas, spreads = column("sigma_m"), column("spread")

    def median(values):
        return float(np.median(values)) if pairs else None

    return {
        "capture_shift_m": SHIFT_M,
        "capture_shift_prediction_m_median": median(shifts),
        "capture_shift_prediction_m_median_ci95": median_ci95(shifts, column("rollout")),
        "capture_shift_pairs": len(pairs),
        "rendered_capture_shift_prediction_m_median": median(column("rendered_move_m")),
        "rendered_capture_shift_prediction_m": [float(v) for v in column("rendered_move_m")],
        "capture_shift_at": "every navigation pose",  # before: the first of each rollout
        "capture_shift_prediction_m": [float(v) for v in shifts],
        "capture_shift_along_offset_m": [float(v) for v in follows],
        "capture_shift_sigma_m": [float(v) for v in sigmas],
        "capture_shift_rollout": [int(v) for v in column("rollout")],
        "capture_shift_along_offset_m_mean": float(np.mean(follows)) if pairs else None,
        "capture_shift_same_mode": [bool(v) for v in same_modes],
        "capture_shift_mode_switch_fraction": (float(1.0 - np.mean(same_modes)) if pairs else None),
        "capture_shift_along_offset_m_mean_same_mode": (
            float(np.mean(np.asarray(follows)[same_modes])) if any(same_modes) else None
        ),
        "capture_shift_in_sigmas_median": median(np.divide(shifts, sigmas)) if pairs else None,
        "capture_shift_mahalanobis_median": median([m for m, _ in spreads]),
        "capture_shift_across_m_median": median([a for _, a in spreads]),
    }
