# Pick: lift the chip box >= 10 cm above the table and hold it 1 s.
# Run: python -m n2m_drake.simulate --scenario_file diagrams/pick.yaml
task: pick
seed: 0
robot:
  base:
    start_pose: [-0.40, 0.0, 0.0]
directives:
- add_model: {name: room, file: package://n2m_models/scene/room.sdf}
- add_weld: {parent: world, child: room::room_link}
- add_model: {name: table, file: package://n2m_models/scene/table.sdf}
- add_weld:
    parent: world
    child: table::table_link
    X_PC: {translation: [0.90, 0.0, 0.0], rotation: !Rpy {deg: [0, 0, 180]}}
- add_model:
    name: chip_box
    file: package://n2m_models/scene/chip_box.sdf
    default_free_body_pose:
      chip_box_link:
        base_frame: table::top_center
        translation: [0.0, 0.0, 0.0505]
        # Long side pointing at the robot; the fingers close across the 5 cm side.
        rotation: !Rpy {deg: [0, 0, 90]}
randomization:
# The table moves in the room (walls 3-4 m away) so that nothing but the table and the box
# tells where the task is: a learned predictor cannot locate the reference pose by the walls.
- {model: table, x_m: [-0.2, 0.2], y_m: [-0.4, 0.4], yaw_deg: [-30, 30]}
# A 0.3 x 0.8 m band near the table's front edge (the top frame's +x faces the
# robot): the reference pose, 0.55 m in front of the box, stays clear of the table.
- {model: chip_box, x_m: [0.0, 0.20], y_m: [-0.4, 0.4], yaw_deg: [-30, 30]}
# Furniture colours, drawn only when the scenario sets appearance_seed (the generalization
# study, n2m_drake.scene); without it every model keeps its own colours.
appearance:
- {model: table}
- {model: room}
