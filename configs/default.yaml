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
  noise: gamma
  gaussian_sigma: 0.001
  gamma_shape: 1000.0
  correlated_sigma: 0.5
sim:
  scene_type: pile
  objects: 5
  split: train
  object_set: meshes/objects.yaml
  gripper: panda
  time_step: 0.004166666666666667
  workspace_size: 0.3
  drop_height: 0.2
  settle_max_steps: 2000
  settle_speed: 0.005
  pregrasp_offset: 0.05
  lift_height: 0.1
  lift_vertical_above_deg: 60.0
  success_min_gap_frac: 0.1
  hand_speed: 0.15
perception:
  workspace_min:
  - -0.2
  - -0.2
  - -0.01
  workspace_max:
  - 0.2
  - 0.2
  - 0.3
  voxel_size: 0.003
  normal_radius: 0.015
  normal_max_nn: 30
  min_object_points: 30
candidates:
  num_samples: 500
  num_orientations: 8
  num_finger_placements: 10
  frame_radius: 0.01
  friction_deg: 20.0
  min_points_closing: 6
  approach_step: 0.005
  table_remove: true
  seed: 0
descriptors:
  image_size: 60
  channels: 15
scoring:
  kind: cnn
  weights: ''
  batch_size: 512
segmentation:
  kind: maskrcnn
  weights: ''
  norm: group
  input_width: 320
  input_height: 240
  score_thresh: 0.5
  mask_thresh: 0.5
  plane_distance: 0.005
  cluster_eps: 0.01
  cluster_min_points: 30
screening:
  enabled: true
  iou_i: 0.7
  iou_j: 0.1
runtime:
  precision: bf16
  device: auto
  threads: 2
