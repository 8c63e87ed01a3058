# Close drawer: push the drawer to within 1 cm of closed.
# The task module pulls the drawer out by a random 0.15-0.25 m at reset; the robot is
# placed at one of the task's two reference poses (left/right of the drawer front) or
# an offset from it by the rollout.
task: close_drawer
seed: 0
robot:
  base:
    start_pose: [0.10, 0.0, 0.0]
directives:
- add_model: {name: room, file: package://n2m_models/scene/room.sdf}
- add_weld: {parent: world, child: room::room_link}
- add_model:
    name: drawer_unit
    file: package://n2m_models/scene/drawer_unit.sdf
    default_joint_positions: {drawer_slide: [0.20]}
- add_weld:
    parent: world
    child: drawer_unit::carcass_link
    X_PC: {translation: [1.00, 0.0, 0.0], rotation: !Rpy {deg: [0, 0, 180]}}
randomization:
- {model: drawer_unit, x_m: [-0.1, 0.1], y_m: [-0.2, 0.2], yaw_deg: [-10, 10]}
# Furniture colours, drawn only when the scenario sets appearance_seed (the generalization
# study, n2m_drake.scene); without it every model keeps its own colours.
appearance:
- {model: drawer_unit}
- {model: room}
