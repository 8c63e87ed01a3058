"""The stages' manipulation policies in one arm controller, switched by the sequencer."""

from __future__ import annotations

import numpy as np

from n2m_drake.control.diff_ik import TcpKinematics, tcp_state
from n2m_drake.policies.controller import IK_PERIOD_S, PolicyController


class StagePolicyController(PolicyController):
    """`PolicyController` for several stages: runs stage k's policy while the ``stage`` input
    is k, and otherwise brings the arm back to its home configuration (joint by joint, no
    faster than ``return_rate_radps``) with the gripper command held.

    .. pydrake_system::

        name: StagePolicyController
        input_ports:
        - image
        - arm.position_measured
        - gripper.position_measured
        - base.pose_measured
        - body_poses (cheat)
        - stage
        output_ports:
        - arm.position_command
        - gripper.position_command

    ``stage`` is the active stage's index, or −1 for none (the sequencer's ``policy.stage``
    output). When a stage starts, its policy is reset and the joint set-points and TCP target
    restart from the measured arm. ``privileged_fns[k]`` (or None) gives stage k's
    ground-truth observation entries — scripted experts only (``body_poses`` is a cheat).
    """

    def __init__(
        self,
        policies: list,
        privileged_fns: list,
        kinematics: TcpKinematics,
        home_q,
        *,
        return_rate_radps: float = 0.8,
        **kwargs,
    ):
        super().__init__(policies[0], kinematics, home_q, privileged_fn=privileged_fns[0], **kwargs)
        self.policies = list(policies)
        self.privileged_fns = list(privileged_fns)
        self._home_q = np.asarray(home_q, dtype=float)
        self._return_step = return_rate_radps * IK_PERIOD_S
        self._stage = self.DeclareVectorInputPort("stage", 1)
        # The stage whose policy ran at the last tick (−1: none).
        self._xa = self.DeclareDiscreteState([-1.0])
        self.policy_steps_per_stage = [0] * len(policies)

    def _update(self, context, discrete_state):
        stage = int(round(self._stage.Eval(context)[0])) if self._stage.HasValue(context) else -1
        active = int(context.get_discrete_state(self._xa).get_value()[0])
        x = context.get_discrete_state(self._xd).get_value().copy()
        if stage < 0:
            # Home, at a bounded joint speed; the gripper keeps its command (a held box stays).
            q_cmd = x[:7] + np.clip(self._home_q - x[:7], -self._return_step, self._return_step)
            x[:7], x[7:11], x[12] = q_cmd, tcp_state(self._kin, q_cmd), 0.0
            discrete_state.set_value(self._xd, x)
            discrete_state.set_value(self._xa, [-1.0])
            return
        if stage != active:
            self.policy = self.policies[stage]
            self._privileged_fn = self.privileged_fns[stage]
            self.policy.reset()
            q = np.array(self._q.Eval(context))
            x[:7], x[7:11], x[12] = q, tcp_state(self._kin, q), 0.0
            discrete_state.set_value(self._xd, x)
            discrete_state.set_value(self._xa, [float(stage)])
            return
        steps = self.policy_steps
        super()._update(context, discrete_state)
        self.policy_steps_per_stage[stage] += self.policy_steps - steps
