"""The N2M predictor: the learned pose preference of the manipulation policy (design §5).

A thin adapter from the predictor interface to `n2m.inference.N2MInference`; it reads only
the observation's cloud and base pose (no target hint, no ground truth).
"""

from __future__ import annotations

import time

import numpy as np

from n2m_drake.n2m.ensemble import load_ensemble
from n2m_drake.n2m.inference import InferenceConfig, N2MInference
from n2m_drake.paths import repo_path
from n2m_drake.predictors.base import Observation, PosePrediction
from n2m_drake.predictors.config import N2M
from n2m_drake.tasks import stages


class N2MPredictor:
    """Loads an `n2m.train` checkpoint and predicts with it.

    The checkpoint's training task (stored in it) must be ``task`` or one of its stages when
    both are known: a pick checkpoint asked to place the robot for close_drawer is a
    configuration error, for pick_drop it serves the pick stage.
    """

    name = "n2m"

    def __init__(self, config: N2M, task: str | None = None, **_context) -> None:
        if not config.checkpoint:
            raise ValueError("N2MPredictor needs config.checkpoint")
        self.config = config
        path = repo_path(config.checkpoint)
        # The ensemble's checkpoints share the first's task (and input): `load_ensemble`.
        members = load_ensemble([path, *(repo_path(p) for p in config.ensemble)])
        loaded = members[0]
        trained_for = loaded.extra.get("task")
        if task is not None and trained_for is not None and trained_for not in stages(task):
            raise ValueError(f"{path} was trained for task {trained_for!r}, not {task!r}")
        inference = InferenceConfig.for_checkpoint(
            loaded.extra,
            num_samples=config.num_samples,
            seed=config.seed,
            num_draws=config.num_draws,
            draw_order=config.draw_order,
        )
        self.checkpoint = path
        self.inference = N2MInference([member.model for member in members], inference)

    def predict(self, observation: Observation) -> PosePrediction:
        t0 = time.perf_counter()
        result = self.inference.predict(observation.cloud, observation.X_WB)
        return PosePrediction(
            X_WB=result.X_WB if result.collision_free else None,
            collision_free=result.collision_free,
            candidates_tried=result.candidates_tried,
            time_s=time.perf_counter() - t0,
            diagnostics={
                "weights": result.weights,
                "means_W": result.means_W,
                "covariances": result.covariances,
                "timing_ms": result.timing_ms,
                "best_mode_W": np.asarray(result.means_W[0]),
            },
        )
