"""The Sequencer: one LeafSystem with a discrete mode that runs the stages (design §7).

Per stage: NAVIGATE (plan to a navigation end pose drawn in the stage's task area from which
the head camera sees the target, drive there) → PERCEIVE (the head camera's view joins the
map) → PREDICT (the stage's predictor system) → REPOSITION (plan and drive to the predicted
pose; with ``replan_on_change`` re-predict when the scene changes; with ``repredict_m``
PERCEIVE and PREDICT once more from the pose reached, and drive again if that lands
elsewhere) → MANIPULATE (the stage's policy until the task's monitor reports success or
failure, or its timeout) → the next stage, DONE or
FAILED. Every failure is recorded as an outcome with a reason, never raised.

The station's plant state arrives on an input; the sequencer copies it into a private
context of the station (``scratch``) to capture clouds there (the stitched map capture turns
the base kinematically, as `Station.capture_stitched_cloud` does) and to run the task
monitors, whose clocks then start at the stage's manipulation start.
"""

from __future__ import annotations

import copy
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import ContactResults
from pydrake.systems.framework import BasicVector, LeafSystem

from n2m_drake.control.ik import TCP_FRAME
from n2m_drake.perception.cloud import DepthView
from n2m_drake.planning.ompl_planner import BasePlanner
from n2m_drake.planning.trajectory import Limits, time_parameterize
from n2m_drake.predictors.base import PosePrediction
from n2m_drake.sequence.config import SequenceConfig
from n2m_drake.sequence.core import (
    TERMINAL,
    Mode,
    SceneMap,
    SequenceState,
    Stage,
    StageRecord,
    capture_view,
    nearest_reference,
    points_near,
    robot_scene_contact,
    sample_navigation_pose,
    scene_changes,
)
from n2m_drake.tasks.base import MANIPULATING_BODIES

NAV_STREAM = 21
ARM_HOME_TOLERANCE_RAD = 0.03
CHANGE_RADIUS_M = 1.0


class Sequencer(LeafSystem):
    """Runs the stages of a sequence; see the module docstring.

    .. pydrake_system::

        name: Sequencer
        input_ports:
        - plant.state
        - contact_results
        - stage0.prediction
        - ...
        output_ports:
        - base.pose_command
        - policy.stage
        - mode
        - records
        - stage0.target_hint (cheat)
        - stage0.reference_pose_cheat
        - ...

    ``stage<k>.prediction`` is stage k's predictor output (read in PREDICT only, so the
    predictor runs then); ``stage<k>.target_hint`` the stage target's position (simulator
    ground truth, for the baselines that need a hint) and ``stage<k>.reference_pose_cheat``
    its reference poses (ground truth, the Oracle's). ``base.pose_command`` follows the
    current time-parameterized plan (and holds between plans); ``policy.stage`` is the stage
    whose policy runs (−1: none, the arm returns home); ``mode`` the Mode; ``records`` the
    list of StageRecord.
    """

    def __init__(
        self,
        station,
        stages: list[Stage],
        planner: BasePlanner,
        config: SequenceConfig,
        limits: Limits,
        seed: int = 0,
    ):
        super().__init__()
        self.station = station
        self.stages = stages
        self.planner = planner
        self.config = config
        self.limits = limits
        self.seed = int(seed)
        self.scene_map = SceneMap(held_radius_m=config.held_object_radius_m)
        self._checker = None
        self._checker_version = -1
        self._monitor = None
        plant = station.plant
        self._scratch = None  # a root context of the whole Diagram: see `attach`
        self._scratch_plant = None
        self._home_q = np.asarray(station.scenario.robot.arm.home_q, float)
        arm = station.arm_instance
        self._arm_q_index = [
            plant.GetJointByName(f"panda_joint{i}", arm).position_start() for i in range(1, 8)
        ]
        self._tcp = plant.GetFrameByName(TCP_FRAME, arm)
        robot = set()
        for instance in (station.base_instance, arm):
            robot.update(int(i) for i in plant.GetBodyIndices(instance))
        self._robot_bodies = robot
        self._allowed = {int(plant.GetBodyByName(n, arm).index()) for n in MANIPULATING_BODIES}

        nx = plant.num_multibody_states()
        self._state_in = self.DeclareVectorInputPort("plant.state", nx)
        self._contacts_in = self.DeclareAbstractInputPort(
            "contact_results", AbstractValue.Make(ContactResults())
        )
        self._prediction_in = [
            self.DeclareAbstractInputPort(
                f"stage{k}.prediction", AbstractValue.Make(PosePrediction(None, False))
            )
            for k in range(len(stages))
        ]
        # Discrete state: [mode, stage, time the mode was entered].
        self._xd = self.DeclareDiscreteState([float(Mode.NAVIGATE), 0.0, 0.0])
        records = [StageRecord(s.task.name, s.predictor) for s in stages]
        self._xa = self.DeclareAbstractState(AbstractValue.Make(SequenceState(records)))
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period_s, 0.0, self._update)
        state_ticket = {self.all_state_ticket()}
        self.DeclareVectorOutputPort(
            "base.pose_command", 3, self._calc_base_command, {self.all_state_ticket(),
                                                               self.time_ticket()}
        )  # fmt: skip
        self.DeclareVectorOutputPort("policy.stage", 1, self._calc_policy_stage, state_ticket)
        self.DeclareVectorOutputPort(
            "mode", 1, lambda c, o: o.SetFromVector(self._mode_vector(c)[:1]), state_ticket
        )
        self.DeclareAbstractOutputPort(
            "records",
            lambda: AbstractValue.Make([]),
            lambda c, o: o.set_value([r.to_dict() for r in self._seq(c).records]),
            state_ticket,
        )
        plant_state = {self._state_in.ticket()}
        for k, stage in enumerate(stages):
            self.DeclareVectorOutputPort(
                f"stage{k}.target_hint", 3, self._target_hint_calc(k), plant_state
            )
            self.DeclareVectorOutputPort(
                f"stage{k}.reference_pose_cheat",
                3 * stage.task.num_modes,
                self._reference_calc(k),
                plant_state,
            )

    # -- state access ------------------------------------------------------------------------

    def _mode_vector(self, context) -> np.ndarray:
        return context.get_discrete_state(self._xd).get_value()

    def _seq(self, context) -> SequenceState:
        return context.get_abstract_state(int(self._xa)).get_value()

    def mode(self, context) -> Mode:
        """The current Mode (``context``: the sequencer's own context)."""
        return Mode(int(self._mode_vector(context)[0]))

    def records(self, context) -> list[dict]:
        return [r.to_dict() for r in self._seq(context).records]

    def set_start(self, context, X_WB) -> None:
        """Starts a run: holds the base command at X_WB until the first plan (call after
        placing the base) and forgets the map of any earlier run of this diagram."""
        self.scene_map = SceneMap(held_radius_m=self.config.held_object_radius_m)
        self._checker, self._checker_version, self._monitor = None, -1, None
        seq = copy.deepcopy(self._seq(context))
        seq.hold_pose = np.asarray(X_WB, float).copy()
        context.SetAbstractState(int(self._xa), seq)

    # -- scratch context: captures and ground-truth queries --------------------------------

    def attach(self, diagram) -> None:
        """Creates the private scratch context from the built root Diagram (the station's
        helpers and the task monitors address their subsystems from the root)."""
        self._scratch = diagram.CreateDefaultContext()
        self._scratch_plant = self.station.plant.GetMyMutableContextFromRoot(self._scratch)

    def _sync(self, context, time_s: float) -> None:
        self.station.plant.SetPositionsAndVelocities(
            self._scratch_plant, self._state_in.Eval(context)
        )
        self._scratch.SetTime(time_s)

    def _target_hint_calc(self, k):
        def calc(context, output: BasicVector):
            self._sync(context, 0.0)
            output.SetFromVector(self.stages[k].task.target_position(self.station, self._scratch))

        return calc

    def _reference_calc(self, k):
        def calc(context, output: BasicVector):
            self._sync(context, 0.0)
            poses = self.stages[k].task.reference_poses(self.station, self._scratch)
            output.SetFromVector(np.asarray(poses, float).reshape(-1))

        return calc

    def _base_pose(self) -> np.ndarray:
        return self.station.base_pose(self._scratch)

    def _gripper_W(self) -> np.ndarray:
        return self._tcp.CalcPoseInWorld(self._scratch_plant).translation()

    def _checker_now(self):
        if self._checker_version != self.scene_map.version:
            self._checker = self.planner.checker(self.scene_map.grid)
            self._checker_version = self.scene_map.version
        return self._checker

    # -- outputs ----------------------------------------------------------------------------

    def _calc_base_command(self, context, output: BasicVector):
        seq = self._seq(context)
        if seq.trajectory is None:
            output.SetFromVector(seq.hold_pose)
        else:
            output.SetFromVector(seq.trajectory.value(context.get_time() - seq.trajectory_t0))

    def _calc_policy_stage(self, context, output: BasicVector):
        mode, stage, _ = self._mode_vector(context)
        output.SetFromVector([stage if Mode(int(mode)) == Mode.MANIPULATE else -1.0])

    # -- the mode logic ---------------------------------------------------------------------

    def _update(self, context, state):
        mode_value, stage_value, t_mode = self._mode_vector(context)
        mode, k = Mode(int(mode_value)), int(stage_value)
        if mode in TERMINAL:
            return
        t = context.get_time()
        seq = copy.deepcopy(self._seq(context))
        self._sync(context, t)
        handler = {
            Mode.NAVIGATE: self._navigate,
            Mode.PERCEIVE: self._perceive,
            Mode.PREDICT: self._predict,
            Mode.REPOSITION: self._reposition,
            Mode.MANIPULATE: self._manipulate,
        }[mode]
        new_mode, new_k = handler(context, seq, k, t, t - t_mode)
        if (new_mode, new_k) != (mode, k):
            times = seq.records[k].times_s
            times[mode.name.lower()] = times.get(mode.name.lower(), 0.0) + t - t_mode
            seq.entered = False
            t_mode = t
        state.get_mutable_discrete_state(self._xd).SetFromVector([float(new_mode), new_k, t_mode])
        state.get_mutable_abstract_state(int(self._xa)).set_value(seq)

    def _fail(self, seq, k: int, mode: Mode, reason: str):
        rec = seq.records[k]
        rec.outcome, rec.failed_in, rec.reason = "failed", mode.name.lower(), reason
        seq.trajectory, seq.hold_pose = None, self._base_pose()
        return Mode.FAILED, k

    def _plan(self, seq, rec, mode: Mode, goal, t: float):
        """Plans from the measured pose to `goal` in the map; starts the trajectory."""
        wall = time.perf_counter()
        result = self.planner.plan(self._checker_now(), self._base_pose(), goal)
        rec.wall_s["plan"] = rec.wall_s.get("plan", 0.0) + time.perf_counter() - wall
        summary = result.summary()
        summary.pop("path")
        rec.plans.append({"mode": mode.name.lower(), "waypoints": len(result.path), **summary})
        if result.success:
            seq.trajectory = time_parameterize(result.path, self.limits, self.planner.config.drive)
            seq.trajectory_t0 = t
            seq.target_pose = np.asarray(goal, float)
        return result

    def _follow(self, context, seq, k: int, mode: Mode, t: float, dt: float, timeout_s: float):
        """Tracks the trajectory: True when it ended and the base settled, a (mode, stage)
        on failure, None while it runs."""
        rec = seq.records[k]
        contact = robot_scene_contact(
            self._contacts_in.Eval(context), self.station.plant, self._robot_bodies, self._allowed
        )
        rec.base_motion_checks += 1
        if contact is not None:
            rec.base_motion_contacts += 1
            rec.first_contact = rec.first_contact or contact
            return self._fail(seq, k, mode, f"collision:{contact}")
        if dt > timeout_s:
            return self._fail(seq, k, mode, "timeout")
        if t >= seq.trajectory_t0 + seq.trajectory.duration_s + self.config.settle_s:
            seq.hold_pose = seq.trajectory.end
            seq.trajectory = None
            return True
        return None

    def _navigate(self, context, seq, k, t, dt):
        rec = seq.records[k]
        if seq.entered:
            done = self._follow(context, seq, k, Mode.NAVIGATE, t, dt,
                                self.config.navigate_timeout_s)  # fmt: skip
            if isinstance(done, tuple):
                return done
            return (Mode.PERCEIVE, k) if done else (Mode.NAVIGATE, k)
        if dt > self.config.navigate_timeout_s:
            return self._fail(seq, k, Mode.NAVIGATE, "timeout")
        q = self.station.plant.GetPositions(self._scratch_plant)[self._arm_q_index]
        if np.abs(q - self._home_q).max() > ARM_HOME_TOLERANCE_RAD:
            return Mode.NAVIGATE, k  # the arm is still on its way home
        wall = time.perf_counter()
        self.scene_map.add(self.station.capture_stitched_cloud(self._scratch), self._gripper_W())
        rec.wall_s["map"] = time.perf_counter() - wall
        task = self.stages[k].task
        X_WRef = task.reference_poses(self.station, self._scratch)[0]
        p_target = task.target_position(self.station, self._scratch)
        rng = np.random.default_rng([self.seed, NAV_STREAM, k])
        probe = self._scratch.Clone()

        def sees_target(pose) -> bool:
            self.station.set_base_pose(probe, pose)
            return self.station.target_visibility(probe, p_target) is None

        reason = "no_free_navigation_pose"
        for _ in range(self.config.nav_pose_tries):
            nav = sample_navigation_pose(X_WRef, p_target, self._checker_now(), rng, sees_target)
            if nav is None:
                break
            result = self._plan(seq, rec, Mode.NAVIGATE, nav, t)
            if result.success:
                rec.navigation_pose = [float(v) for v in nav]
                seq.entered = True
                return Mode.NAVIGATE, k
            reason = result.reason
        return self._fail(seq, k, Mode.NAVIGATE, reason)

    def _view(self, k: int) -> tuple[DepthView, np.ndarray]:
        """Captures the head camera now: the cloud joins the map; returns the capture's
        DepthView and its points near the stage target, for change detection."""
        cloud, view = capture_view(self.station, self._scratch)
        self.scene_map.add(cloud, self._gripper_W())
        p_target = self.stages[k].task.target_position(self.station, self._scratch)
        return view, points_near(cloud, p_target, CHANGE_RADIUS_M)

    def _perceive(self, context, seq, k, t, dt):
        rec = seq.records[k]
        wall = time.perf_counter()
        (seq.view, seq.view_points), seq.last_view_t = self._view(k), t
        rec.wall_s["perceive"] = time.perf_counter() - wall
        return Mode.PREDICT, k

    def _predict(self, context, seq, k, t, dt):
        rec = seq.records[k]
        wall = time.perf_counter()
        prediction = self._prediction_in[k].Eval(context)
        rec.wall_s["predict"] = rec.wall_s.get("predict", 0.0) + time.perf_counter() - wall
        rec.predictions += 1
        if seq.repredicted and rec.repredicted_pose is None:
            # The second look (`repredict_m`): move again only for a pose clearly elsewhere.
            if prediction.X_WB is None:
                return Mode.MANIPULATE, k
            rec.repredicted_pose = [float(v) for v in prediction.X_WB]
            gap = np.hypot(*(np.asarray(prediction.X_WB)[:2] - self._base_pose()[:2]))
            if gap <= self.config.repredict_m:
                return Mode.MANIPULATE, k
            rec.moved_again = True
        if prediction.X_WB is None:
            return self._fail(seq, k, Mode.PREDICT, "no_collision_free_pose")
        rec.predicted_pose = [float(v) for v in prediction.X_WB]
        references = self.stages[k].task.reference_poses(self.station, self._scratch)
        ref, rec.reference_dist_m, rec.reference_yaw_deg = nearest_reference(
            prediction.X_WB, references
        )
        rec.reference_pose = [float(v) for v in ref]
        result = self._plan(seq, rec, Mode.REPOSITION, prediction.X_WB, t)
        if not result.success:
            return self._fail(seq, k, Mode.REPOSITION, result.reason)
        return Mode.REPOSITION, k

    def _reposition(self, context, seq, k, t, dt):
        rec = seq.records[k]
        cfg = self.config
        if cfg.replan_on_change and t - seq.last_view_t >= cfg.replan_period_s:
            view, points = self._view(k)
            seq.last_view_t = t
            changes = scene_changes(seq.view, seq.view_points, view, points, cfg.change_margin_m)
            if changes >= cfg.change_points:
                rec.replans += 1
                seq.view, seq.view_points = view, points
                return Mode.PREDICT, k
        done = self._follow(context, seq, k, Mode.REPOSITION, t, dt, cfg.reposition_timeout_s)
        if isinstance(done, tuple):
            return done
        if not done:
            return Mode.REPOSITION, k
        pose = self._base_pose()
        rec.base_error_m = float(np.hypot(*(pose[:2] - seq.target_pose[:2])))
        if cfg.repredict_m > 0 and not seq.repredicted:
            seq.repredicted = True
            return Mode.PERCEIVE, k
        return Mode.MANIPULATE, k

    def _manipulate(self, context, seq, k, t, dt):
        rec = seq.records[k]
        if not seq.entered:
            # The monitor's clock starts with the manipulation.
            self._sync(context, 0.0)
            self._monitor = self.stages[k].task.make_monitor(self.station, self._scratch)
            seq.entered = True
        self._sync(context, dt)
        status = self._monitor.check(self._scratch)
        budget_s = self.config.manipulate_timeout_s
        if not status.done and budget_s > 0 and dt >= budget_s:
            return self._fail(seq, k, Mode.MANIPULATE, "timeout")
        if not status.done:
            return Mode.MANIPULATE, k
        if not status.success:
            return self._fail(seq, k, Mode.MANIPULATE, status.reason or "failed")
        rec.outcome = "success"
        if k + 1 < len(self.stages):
            seq.repredicted = False
            return Mode.NAVIGATE, k + 1
        return Mode.DONE, k
