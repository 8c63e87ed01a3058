"""The base planner's config: the ``planner`` field of a Scenario (design §7).

Kept free of heavy imports (no OMPL) so that loading a scenario stays fast.
"""

from dataclasses import dataclass

# OMPL geometric planners these bindings offer (OMPL 2.0.1 has no LazyPRM/AIT*/EIT*).
# The asymptotically optimal ones (RRTstar, PRMstar, BITstar, ...) refine until `timeout_s`.
PLANNER_ALGORITHMS = (
    "RRTConnect",
    "RRT",
    "RRTstar",
    "InformedRRTstar",
    "SORRTstar",
    "AORRTC",
    "PRM",
    "PRMstar",
    "KPIECE1",
    "BKPIECE1",
    "LBKPIECE1",
    "BITstar",
    "FMT",
    "BFMT",
)
DRIVE_MODES = ("holonomic", "differential")


@dataclass
class BasePlannerConfig:
    """OMPL SE(2) planning of the base footprint against the occupancy grid.

    Attributes:
        algorithm: the OMPL geometric planner, one of ``PLANNER_ALGORITHMS``.
        drive: ``holonomic`` (x, y, θ interpolated together along each segment) or
            ``differential`` (turn in place to the segment's heading, drive straight,
            turn to the next waypoint's yaw: turn–drive–turn, forward only).
        timeout_s: planning time budget; running out is the outcome ``no_path``.
        resolution_m: validity-checking resolution along a motion: no point of the footprint
            moves farther between two checked poses (set explicitly rather than OMPL's 1 %
            of the space's extent). One 2 cm cell: each check covers every position in its
            cell (`FootprintChecker`).
        inflation_m: footprint safety margin on every side (the footprint lookup is already
            conservative by a few cm: cells count whole, yaw bins are 5° wide).
        simplify: shortcut and smooth the solution (OMPL's PathSimplifier).
        simplify_time_s: time budget of the simplification.
        max_accel_mps2: base translational acceleration limit for the time parameterization.
        max_yaw_accel_radps2: base yaw acceleration limit.
        goal_tolerance_m: SE(2) distance at which the goal counts as reached by the planner.
        seed: seeds OMPL's random number generator, reseeded for every query (see
            `BasePlanner`), so plans do not depend on what the process planned before.
    """

    algorithm: str = "RRTConnect"
    drive: str = "holonomic"
    timeout_s: float = 1.0
    resolution_m: float = 0.02
    inflation_m: float = 0.0
    simplify: bool = True
    simplify_time_s: float = 0.05
    max_accel_mps2: float = 0.5
    max_yaw_accel_radps2: float = 1.5
    goal_tolerance_m: float = 1e-3
    seed: int = 0

    def validate(self) -> list[tuple[str, str]]:
        """(field, problem) pairs; empty when the config is usable."""
        problems = []
        if self.algorithm not in PLANNER_ALGORITHMS:
            problems.append(
                (
                    "algorithm",
                    f"unknown planner {self.algorithm!r}; choose one of "
                    f"{', '.join(PLANNER_ALGORITHMS)}",
                )  # fmt: skip
            )
        if self.drive not in DRIVE_MODES:
            problems.append(("drive", f"must be one of {', '.join(DRIVE_MODES)}"))
        for name in (
            "timeout_s",
            "resolution_m",
            "simplify_time_s",
            "max_accel_mps2",
            "max_yaw_accel_radps2",
            "goal_tolerance_m",
        ):
            if not getattr(self, name) > 0:
                problems.append((name, f"must be positive, got {getattr(self, name)}"))
        if self.inflation_m < 0:
            problems.append(("inflation_m", f"must be >= 0, got {self.inflation_m}"))
        return problems
