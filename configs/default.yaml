gripper: panda
camera:
  width: 640
  height: 480
  fx: 540.0
  fy: 540.0
  cx: 320.0
  cy: 240.0
  near: 0.05
  far: 2.0
  depth_scale: 1000.0
  polar_deg: 60.0
  distance: 0.6
  azimuth_deg: 0.0
  randomize_view: false
  polar_jitter_deg: 15.0
  distance_jitter: 0.1
  azimuth_draw: attempt
  target_height: 0.0
  noise: gamma
  gaussian_sigma: 0.001
  gamma_shape: 1000.0
  gp_rate: 0.5
  gp_sigma: 0.005
  gp_scale: 4.0
  gp_interpolation: bicubic
render:
  randomize: false
  arrangement: scene
  texture_prob: 0.7
  table_texture_prob: 0.7
  texture_size: 128
  distractors_max: 3
  background_prob: 0.8
  fx_range:
  - 380.0
  - 620.0
  principal_jitter: 12.0
  distance_range:
  - 0.4
  - 1.2
  polar_range_deg:
  - 0.0
  - 65.0
  roll_deg: 10.0
  target_jitter: 0.05
  light_elevation_deg:
  - 20.0
  - 90.0
  ambient_range:
  - 0.3
  - 0.8
  diffuse_range:
  - 0.2
  - 0.8
  specular_range:
  - 0.0
  - 0.5
  shadow_prob: 0.8
sim:
  protocol: mrgpd
  scene_type: pile
  objects: 5
  split: train
  object_set: meshes/objects.yaml
  time_step: 0.004166666666666667
  workspace_size: 0.3
  drop_height: 0.2
  settle_max_steps: 2000
  settle_speed: 0.005
  lift_height: 0.1
  lift_vertical_above_deg: 60.0
  success_min_gap_frac: 0.1
  hand_speed: 0.1
  hand_step: 0.002
  pregrasp_opening: full
  open_margin: 0.02
  approach_contact: stop
  contact_backoff: 0.003
  approach_overshoot: 0.02
  use_guarded_overshoot: true
  pregrasp_check: true
  success_hold_s: 0.25
  solver_iterations: 150
  object_friction: 0.8
  table_friction: 0.6
  pile_box_size: 0.16
  packed_margin: 0.04
  packed_gap: 0.004
  packed_attempts: 12
  object_scale_pile:
  - 1.0
  - 1.0
  object_scale_packed:
  - 1.0
  - 1.0
perception:
  workspace_min:
  - -0.2
  - -0.2
  - -0.06
  workspace_max:
  - 0.2
  - 0.2
  - 0.3
  voxel_size: 0.003
  normal_radius: 0.015
  normal_max_nn: 30
  min_object_points: 30
  table_height: null
  table_prior: true
  depth_scale_range:
  - 0.9
  - 1.1
  table_distance: 0.005
  table_min_fraction: 0.2
  workspace: null
candidates:
  num_samples: 500
  num_orientations: 8
  num_finger_placements: 10
  approach_cone_deg: 55.0
  topdown_cone_deg: 20.0
  frame_radius: 0.01
  axis_radius: 0.04
  init_bite: 0.01
  approach_step: 0.005
  min_points_closing: 40
  min_grasp_depth: 0.02
  min_grasp_depth_at_table: 0.008
  approach_distance: 0.05
  point_radius: 0.0015
  table_remove: true
  table_clearance: 0.002
  pregrasp_table_clearance: 0.015
  friction_deg: 20.0
  antipodal_min_contacts: 6
  contact_thresh: 0.003
  seed: 0
  min_samples_per_object: 60
  depth_tolerance: 0.03
  depth_tolerance_calibrated: 0.01
  depth_tolerance_top_k: 32
  depth_tolerance_wide: 0.06
  depth_tolerance_far_contacts: false
descriptors:
  image_size: 60
  channels: 15
  volume_depth: 0.0
  volume_width: 0.0
  volume_half_height: 0.0
  shadow_resolution: 10
  shadow_pixel_deg: 0.25
  dtype: uint8
scoring:
  kind: cnn
  weights: ''
  batch_size: 128
  cpu_threads: 1
segmentation:
  kind: maskrcnn
  weights: ''
  input: rgbd
  depth_normals: true
  depth_range: 0.25
  norm: group
  weight_std: false
  input_width: 320
  input_height: 240
  score_thresh: 0.5
  mask_thresh: 0.5
  nms_thresh: 0.5
  object_scores: true
  max_detections: 50
  exclusive_masks: true
  min_exclusive_fraction: 0.5
  rpn_pre_nms_top_n: 500
  rpn_post_nms_top_n: 200
  box_batch_size_per_image: 128
  rpn_pre_nms_top_n_train: 1000
  rpn_post_nms_top_n_train: 300
  rpn_batch_size_per_image: 256
  channels_last: false
  train_cache: ''
  mask_head_channels: 256
  mask_head_layers: 4
  backbone_depth: 50
  backbone_width: 64
  fpn_channels: 256
  box_head_size: 1024
  plane_min_fraction: 0.1
  cluster_eps: 0.01
  cluster_voxel: 0.003
  cluster_density: 5
  cluster_min_points: 30
  unexplained_clusters: true
  unexplained_margin: 0.01
  unexplained_join_fraction: 0.2
  wall_thickness: 0.01
screening:
  enabled: true
  iou_i: 0.7
  iou_j: 0.1
runtime:
  precision: auto
  device: auto
  backend: onnx              # onnx | torch (ONNX Runtime: no torch at run time; files derived once, cached)
  threads: 2
  max_image_pixels: 8388608   # per image, checked from the PNG header before decoding
output:                       # ROS frame ids in the moveit and gpd formats' headers (TF names)
  world_frame_id: world
  camera_frame_id: camera
train_seg:
  batch: 2
  lr: 0.0002
  weight_decay: 0.0001
  warmup: 300
  clip_grad: 5.0
  seed: 0
  val_scenes: 50
  val_every: 500
  checkpoint_every: 200
  log_every: 10
  low_res_scale: 1.0
  full_size_steps: 0
train_scorer:
  batch_size: 128
  lr: 0.001
  weight_decay: 0.0001
  holdout_every: 10
  seed: 0
  label: registered
