"""Predictor configs: each dataclass is one YAML tag of ``Scenario.predictor``.

``predictor: !N2M {checkpoint: artifacts/checkpoints/pick.pt}`` selects N2M,
``!Reachability {mode: best}`` the IK/collision baseline, and so on. Kept free
of heavy imports so that loading a scenario stays fast.
"""

import typing
from dataclasses import dataclass, field


@dataclass
class Stay:
    """No repositioning: the policy runs where navigation ended."""


@dataclass
class Oracle:
    """The task's reference pose (CHEAT: reads simulator ground truth).

    Attributes:
        reference: which reference pose, for tasks with several (modes).
    """

    reference: int = 0


@dataclass
class Heuristic:
    """The paper's "human intuition" rule: ``distance_m`` in front of the target, facing it,
    nudged to the nearest collision-free pose within ``search_radius_m``.

    The "front" is the side of the target facing the robot's current position.
    """

    distance_m: float = 0.5
    search_radius_m: float = 0.5
    search_step_m: float = 0.05


@dataclass
class N2M:
    """The learned N2M predictor.

    Attributes:
        checkpoint: path of the trained checkpoint (relative to the repo root or absolute).
        num_samples: GMM samples drawn after the mode means.
        seed: seeds the point draw and the sampler.
        num_draws: point draws of the capture run as one batch, their mixtures averaged
            (`n2m.inference.InferenceConfig.num_draws`; 1: the training-time input).
        ensemble: more checkpoints of the same task (and grouping) run beside `checkpoint`
            on the same draws, all mixtures averaged: a steadier prediction (the capture
            shift) for one more forward pass each (the README's capture-shift table, rows
            "ensemble"). Empty: `checkpoint` alone.
        draw_order: how the voxels fed to the network are drawn: "random" (as training
            draws) or "world_hash" (ranked by a hash of their world voxel, so two captures of
            one scene draw the same voxels where they overlap:
            `n2m.inference.InferenceConfig.draw_order`).
    """

    checkpoint: str = ""
    num_samples: int = 100
    seed: int = 0
    num_draws: int = 1
    ensemble: list[str] = field(default_factory=list)
    draw_order: str = "random"


@dataclass
class Reachability:
    """IK + collision reachability baseline (Pinocchio).

    Candidates are drawn in the reachability region (design §3: a 1 × 1 m square ∩ a 1 m
    disc around the target, facing it ±30°; the square is centred the task's reference
    standoff in front of the target, on the side the robot stands). A candidate is feasible
    when its footprint is free in the cloud's occupancy, the arm reaches every task TCP
    target (``n2m_drake.predictors.reach_targets``) from the home configuration within the
    joint limits, and the arm at home and at each target is clear of the cloud's points (the
    target object's own points excluded), of the base and of itself.

    Attributes:
        mode: ``random`` (the paper's baseline: a uniformly random feasible
            pose) or ``best`` (highest manipulability/clearance score).
        num_samples: candidate base poses drawn in the reachability region.
        cross_check: verify the chosen pose with Drake's InverseKinematics +
            MinimumDistanceLowerBoundConstraint on the station's plant (needs the
            ``station`` and ``context`` the observation came from); a candidate that fails
            is replaced by the next one, up to ``max_cross_checks``.
        seed: seeds the sampler (each prediction draws from a fresh generator with it).
        ik_backend: ``batched`` (damped least squares vectorized over all candidates in
            numpy, on the kinematic model Pinocchio parsed) or ``pinocchio`` (Pinocchio's
            own per-candidate CLIK loop: same answers, ~5× slower).
        ik_iterations: damped-least-squares iterations per TCP target.
        position_tolerance_m, angle_tolerance_rad: IK convergence tolerances.
        collision_margin_m: required clearance between arm spheres and cloud points.
        clearance_weight: weight of the clearance term in the ``best`` score
            (manipulability / max + weight · min(clearance, 5 cm) / 5 cm).
        max_cross_checks: candidates tried by the cross-check before giving up.
        cross_check_min_distance_m: the Drake minimum-distance bound.
    """

    mode: str = "random"
    num_samples: int = 256
    cross_check: bool = False
    seed: int = 0
    ik_backend: str = "batched"
    ik_iterations: int = 20
    position_tolerance_m: float = 0.002
    angle_tolerance_rad: float = 0.02
    collision_margin_m: float = 0.01
    clearance_weight: float = 1.0
    max_cross_checks: int = 5
    cross_check_min_distance_m: float = 0.002


@dataclass
class MobiPi:
    """Mobi-π-style policy-aware search (Bayesian optimization over base poses).

    scikit-optimize (extra-trees surrogate, LCB acquisition) over (x, y, θ) in the task area
    around the target; each candidate passes a footprint-collision and a target-in-view
    test, then scores the policy camera's image rendered at the pose against the policy's
    training observations (see ``n2m_drake.predictors.mobipi``).

    Attributes:
        num_initial: random initial evaluations.
        num_iterations: optimizer (LCB) evaluations after the initial ones.
        batch_size: candidates per optimizer ``ask`` (one surrogate fit per batch).
        seed: seeds the optimizer.
        demos: demo directory whose episodes' first frames are the training observations
            (relative to the repo root or absolute).
        checkpoint: policy checkpoint whose conv encoder gives the image features; empty:
            the fixed patch-statistics descriptor (no learning, no download).
        num_references: at most this many training observations (evenly spread).
        top_k_fraction: the score averages this fraction of the best-matching patches
            (default all: renders here are exact, and the best-matching half of the patches
            are uniform table/floor/wall patches that match from almost anywhere).
        kappa: LCB exploration weight (mean − kappa · std).
        acq_samples: random candidates scored by the acquisition per batch.
        fov_margin_px: the target must project this far inside the policy image.
        paper_budget: use a larger budget (50 random + 250 LCB evaluations) instead of
            num_initial / num_iterations.
    """

    num_initial: int = 20
    num_iterations: int = 100
    batch_size: int = 4
    seed: int = 0
    demos: str = ""
    checkpoint: str = ""
    num_references: int = 50
    top_k_fraction: float = 1.0
    kappa: float = 1.0
    acq_samples: int = 2000
    fov_margin_px: float = 8.0
    paper_budget: bool = False


PredictorConfig = typing.Union[N2M, Reachability, Oracle, MobiPi, Heuristic, Stay]  # noqa: UP007
PREDICTOR_TAGS = ("N2M", "Reachability", "Oracle", "MobiPi", "Heuristic", "Stay")
