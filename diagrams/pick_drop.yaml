# Pick and drop: navigate to the table, pick the box, navigate to the bin, drop it.
# Table and bin are placed in a 3 x 5 m area (design §3).
task: pick_drop
seed: 0
robot:
  base:
    start_pose: [-1.5, 0.0, 0.0]
directives:
- add_model: {name: room, file: package://n2m_models/scene/room.sdf}
- add_weld: {parent: world, child: room::room_link}
- add_model: {name: table, file: package://n2m_models/scene/table.sdf}
- add_weld:
    parent: world
    child: table::table_link
    X_PC: {translation: [1.5, 1.2, 0.0], rotation: !Rpy {deg: [0, 0, 180]}}
- add_model:
    name: chip_box
    file: package://n2m_models/scene/chip_box.sdf
    default_free_body_pose:
      chip_box_link:
        base_frame: table::top_center
        translation: [0.0, 0.0, 0.0505]
        rotation: !Rpy {deg: [0, 0, 90]}
- add_model: {name: trash_bin, file: package://n2m_models/scene/trash_bin.sdf}
- add_weld:
    parent: world
    child: trash_bin::bin_link
    X_PC: {translation: [1.5, -1.5, 0.0], rotation: !Rpy {deg: [0, 0, 180]}}
randomization:
- {model: table, x_m: [-0.5, 0.5], y_m: [-0.3, 0.3], yaw_deg: [-30, 30]}
# The box in the pick task's band (diagrams/pick.yaml: 0.15-0.35 m behind the front edge, the
# reference pose clear of the table), so the pick policy and N2M were trained on such layouts.
- {model: chip_box, x_m: [0.0, 0.20], y_m: [-0.3, 0.3], yaw_deg: [-30, 30]}
- {model: trash_bin, x_m: [-0.5, 0.5], y_m: [-0.3, 0.3], yaw_deg: [-30, 30]}
# Each stage names its predictor (an N2M checkpoint must be trained for that stage's task)
# and its policy (empty: artifacts/policies/<task>/cnn.pt). Swap every stage's predictor at
# once with `run_sequence --predictor '!Reachability {mode: best}'`.
sequence:
  stages:
  - task: pick
    predictor: !N2M {checkpoint: artifacts/checkpoints/pick.pt}
  - task: drop
    predictor: !N2M {checkpoint: artifacts/checkpoints/drop.pt}
  # The robot starts anywhere on the far side of the 3 x 5 m layout.
  start_area_m: [-2.2, -1.0, -1.5, 1.5]
planner: {algorithm: RRTConnect, drive: holonomic}
# Furniture colours, drawn only when the scenario sets appearance_seed (the generalization
# study, n2m_drake.scene); without it every model keeps its own colours.
appearance:
- {model: table}
- {model: trash_bin}
- {model: room}
