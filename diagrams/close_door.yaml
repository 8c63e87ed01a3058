# Close door: push the hinged cabinet door to within 5 degrees of closed.
# The task module opens the door to a random 1.0-1.4 rad at reset; the robot is placed
# at the task's reference pose (or an offset from it) by the rollout.
task: close_door
seed: 0
robot:
  base:
    start_pose: [0.0, 0.0, 0.0]
directives:
- add_model: {name: room, file: package://n2m_models/scene/room.sdf}
- add_weld: {parent: world, child: room::room_link}
- add_model:
    name: cabinet
    file: package://n2m_models/scene/cabinet.sdf
    default_joint_positions: {door_hinge: [1.2]}
- add_weld:
    parent: world
    child: cabinet::carcass_link
    X_PC: {translation: [1.00, 0.0, 0.0], rotation: !Rpy {deg: [0, 0, 180]}}
# The counter stands beside the cabinet's hinge side, its front flush with the
# cabinet's; welded to the carcass, it moves with the cabinet's randomization.
- add_model: {name: counter, file: package://n2m_models/scene/counter.sdf}
- add_weld:
    parent: cabinet::carcass_link
    child: counter::counter_link
    X_PC: {translation: [-0.075, -1.10, 0.0]}
randomization:
- {model: cabinet, x_m: [-0.1, 0.1], y_m: [-0.2, 0.2], yaw_deg: [-10, 10]}
# Furniture colours, drawn only when the scenario sets appearance_seed (the generalization
# study, n2m_drake.scene); without it every model keeps its own colours.
appearance:
- {model: cabinet}
- {model: counter}
- {model: room}
