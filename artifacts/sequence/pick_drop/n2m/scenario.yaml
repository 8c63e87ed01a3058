task: pick_drop
seed: 0
directives:
- add_model:
    file: package://n2m_models/scene/room.sdf
    name: room
    default_joint_positions: {}
    default_free_body_pose: {}
- add_weld:
    parent: world
    child: room::room_link
- add_model:
    file: package://n2m_models/scene/table.sdf
    name: table
    default_joint_positions: {}
    default_free_body_pose: {}
- add_weld:
    parent: world
    child: table::table_link
    X_PC:
      translation: [1.5, 1.2, 0.0]
      rotation: !Rpy
        deg: [0.0, 0.0, 180.0]
- add_model:
    file: package://n2m_models/scene/chip_box.sdf
    name: chip_box
    default_joint_positions: {}
    default_free_body_pose:
      chip_box_link:
        base_frame: table::top_center
        translation: [0.0, 0.0, 0.0505]
        rotation: !Rpy
          deg: [0.0, 0.0, 90.0]
- add_model:
    file: package://n2m_models/scene/trash_bin.sdf
    name: trash_bin
    default_joint_positions: {}
    default_free_body_pose: {}
- add_weld:
    parent: world
    child: trash_bin::bin_link
    X_PC:
      translation: [1.5, -1.5, 0.0]
      rotation: !Rpy
        deg: [0.0, 0.0, 180.0]
randomization:
- model: table
  x_m: [-0.5, 0.5]
  y_m: [-0.3, 0.3]
  yaw_deg: [-30.0, 30.0]
- model: chip_box
  x_m: [0.0, 0.2]
  y_m: [-0.3, 0.3]
  yaw_deg: [-30.0, 30.0]
- model: trash_bin
  x_m: [-0.5, 0.5]
  y_m: [-0.3, 0.3]
  yaw_deg: [-30.0, 30.0]
appearance:
- model: table
  hue: [0.0, 1.0]
  saturation: [0.0, 0.7]
  value: [0.25, 0.95]
- model: trash_bin
  hue: [0.0, 1.0]
  saturation: [0.0, 0.7]
  value: [0.25, 0.95]
- model: room
  hue: [0.0, 1.0]
  saturation: [0.0, 0.7]
  value: [0.25, 0.95]
plant_config:
  time_step: 0.002
  use_sampled_output_ports: true
  penetration_allowance: 0.001
  stiction_tolerance: 0.0001
  contact_model: point
  discrete_contact_approximation: sap
  sap_near_rigid_threshold: 1.0
  contact_surface_representation: polygon
  adjacent_bodies_collision_filters: true
robot:
  base_model: package://n2m_models/robot/mobile_base.sdf
  arm_model: package://n2m_models/panda/panda_arm_hand.urdf
  arm_mount_frame: mobile_base::arm_mount
  base:
    start_pose: [-1.5, 0.0, 0.0]
    kp: [20000.0, 20000.0, 8000.0]
    kd: [4000.0, 4000.0, 1200.0]
    max_speed_mps: 0.6
    max_yaw_rate_radps: 1.2
    control_period_s: 0.01
  arm:
    home_q: [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
    kp: [600.0, 600.0, 600.0, 600.0, 300.0, 300.0, 300.0]
    kd: [60.0, 60.0, 60.0, 60.0, 30.0, 30.0, 30.0]
    gripper_kp: 1000.0
    gripper_kd: 40.0
    gripper_start_width_m: 0.08
head_camera:
  width: 320
  height: 240
  focal:
    x: 100.7
    y: 100.7
  center_x: 160.0
  center_y: 120.0
  clipping_near: 0.05
  clipping_far: 20.0
  z_near: 0.1
  z_far: 6.0
  X_PB:
    base_frame: mobile_base::head_camera_mount
    translation: [0.0, 0.0, 0.0]
    rotation: !Rpy
      deg: [-115.0, 0.0, -90.0]
  X_BC:
    translation: [0.0, 0.0, 0.0]
    rotation: {}
  X_BD:
    translation: [0.0, 0.0, 0.0]
    rotation: {}
  renderer_name: vtk
  renderer_class: !RenderEngineVtkParams
    default_clear_color: [0.8, 0.8980392156862745, 1.0]
    lights:
    - type: directional
      color:
        rgba: [1.0, 1.0, 1.0, 1.0]
      attenuation_values: [1.0, 0.0, 0.0]
      position: [0.0, 0.0, 0.0]
      frame: world
      intensity: 0.8
      direction: [0.3, 0.2, -1.0]
      cone_angle: 0.0
    - type: directional
      color:
        rgba: [1.0, 1.0, 1.0, 1.0]
      attenuation_values: [1.0, 0.0, 0.0]
      position: [0.0, 0.0, 0.0]
      frame: world
      intensity: 0.4
      direction: [-0.4, -0.3, -0.6]
      cone_angle: 0.0
    cast_shadows: false
    shadow_map_size: 256
    force_to_pbr: false
    gltf_extensions:
      KHR_texture_basisu:
        warn_unimplemented: false
    backend: ''
  background:
    rgba: [0.8, 0.8980392156862745, 1.0, 1.0]
  name: head_camera
  fps: 10.0
  capture_offset: 0.0
  output_delay: 0.0
  rgb: true
  depth: true
  label: true
  show_rgb: false
  do_compress: true
  lcm_bus: default
policy_camera:
  width: 96
  height: 96
  focal:
    x: 83.13843876330611
    y: 83.13843876330611
  center_x: 48.0
  center_y: 48.0
  clipping_near: 0.05
  clipping_far: 20.0
  z_near: 0.1
  z_far: 6.0
  X_PB:
    base_frame: mobile_base::head_camera_mount
    translation: [0.15, 0.1, -0.25]
    rotation: !Rpy
      deg: [-117.0, 0.0, -105.0]
  X_BC:
    translation: [0.0, 0.0, 0.0]
    rotation: {}
  X_BD:
    translation: [0.0, 0.0, 0.0]
    rotation: {}
  renderer_name: vtk
  renderer_class: !RenderEngineVtkParams
    default_clear_color: [0.8, 0.8980392156862745, 1.0]
    lights:
    - type: directional
      color:
        rgba: [1.0, 1.0, 1.0, 1.0]
      attenuation_values: [1.0, 0.0, 0.0]
      position: [0.0, 0.0, 0.0]
      frame: world
      intensity: 0.8
      direction: [0.3, 0.2, -1.0]
      cone_angle: 0.0
    - type: directional
      color:
        rgba: [1.0, 1.0, 1.0, 1.0]
      attenuation_values: [1.0, 0.0, 0.0]
      position: [0.0, 0.0, 0.0]
      frame: world
      intensity: 0.4
      direction: [-0.4, -0.3, -0.6]
      cone_angle: 0.0
    cast_shadows: false
    shadow_map_size: 256
    force_to_pbr: false
    gltf_extensions:
      KHR_texture_basisu:
        warn_unimplemented: false
    backend: ''
  background:
    rgba: [0.8, 0.8980392156862745, 1.0, 1.0]
  name: policy_camera
  fps: 0.0
  capture_offset: 0.0
  output_delay: 0.0
  rgb: true
  depth: false
  label: false
  show_rgb: false
  do_compress: true
  lcm_bus: default
perception:
  num_captures: 4
  stitch_voxel_m: 0.01
predictor: !Stay {}
planner:
  algorithm: RRTConnect
  drive: holonomic
  timeout_s: 1.0
  resolution_m: 0.02
  inflation_m: 0.0
  simplify: true
  simplify_time_s: 0.05
  max_accel_mps2: 0.5
  max_yaw_accel_radps2: 1.5
  goal_tolerance_m: 0.001
  seed: 0
sequence:
  stages:
  - task: pick
    predictor:
      checkpoint: artifacts/checkpoints/pick.pt
      num_samples: 100
      seed: 0
      num_draws: 1
      ensemble: []
      draw_order: random
    policy: ''
  - task: drop
    predictor:
      checkpoint: artifacts/checkpoints/drop.pt
      num_samples: 100
      seed: 0
      num_draws: 1
      ensemble: []
      draw_order: random
    policy: ''
  start_area_m: [-2.2, -1.0, -1.5, 1.5]
  navigate_timeout_s: 30.0
  reposition_timeout_s: 15.0
  manipulate_timeout_s: 0.0
  settle_s: 0.5
  nav_pose_tries: 5
  replan_on_change: false
  replan_period_s: 0.5
  change_points: 50
  change_margin_m: 0.05
  repredict_m: 0.0
  arm_return_rate_radps: 0.8
  held_object_radius_m: 0.2
  period_s: 0.1
simulation_duration_s: 2.0
target_realtime_rate: 0.0
