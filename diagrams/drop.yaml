# Drop: the box, held at start, ends inside the bin's volume.
# The task module puts the box into the closed gripper at reset; until then it waits on
# the floor.
task: drop
seed: 0
robot:
  base:
    start_pose: [0.20, 0.0, 0.0]
  arm:
    # Closed from the start: the box is put between the fingers at reset.
    gripper_start_width_m: 0.0
directives:
- add_model: {name: room, file: package://n2m_models/scene/room.sdf}
- add_weld: {parent: world, child: room::room_link}
- add_model: {name: trash_bin, file: package://n2m_models/scene/trash_bin.sdf}
- add_weld:
    parent: world
    child: trash_bin::bin_link
    X_PC: {translation: [0.80, 0.0, 0.0], rotation: !Rpy {deg: [0, 0, 180]}}
- add_model:
    name: chip_box
    file: package://n2m_models/scene/chip_box.sdf
    default_free_body_pose:
      chip_box_link: {translation: [-1.0, 1.5, 0.0505]}
randomization:
# Bin x in [0.65, 2.0] m, y in [-1.8, 0.3] m: contains diagrams/pick_drop.yaml's bin placements
# ([1.0, 2.0] x [-1.8, -1.2], yaw 180 ± 30°), so the drop policy and N2M train on those layouts.
- {model: trash_bin, x_m: [-0.15, 1.2], y_m: [-1.8, 0.3], yaw_deg: [-30, 30]}
# Furniture colours, drawn only when the scenario sets appearance_seed (the generalization
# study, n2m_drake.scene); without it every model keeps its own colours.
appearance:
- {model: trash_bin}
- {model: room}
