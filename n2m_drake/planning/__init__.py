"""Base motion planning: OMPL SE(2) paths of the footprint through the occupancy grid, and
their time parameterization within the base's limits (design §7)."""

from n2m_drake.planning.config import DRIVE_MODES, PLANNER_ALGORITHMS, BasePlannerConfig
from n2m_drake.planning.ompl_planner import BasePlanner, PlanResult
from n2m_drake.planning.trajectory import BaseTrajectory, Limits, time_parameterize

__all__ = [
    "DRIVE_MODES",
    "PLANNER_ALGORITHMS",
    "BasePlanner",
    "BasePlannerConfig",
    "BaseTrajectory",
    "Limits",
    "PlanResult",
    "time_parameterize",
]
