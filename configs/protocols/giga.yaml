# sim.protocol: giga -- GIGA's clutter-removal benchmark (UT-Austin-RPL/GIGA; VGN's simulation is
# the same for these parts), applied over the defaults and under any --config file and --set.
# The values below are GIGA's; the behaviours that are not values (packed placement per scene,
# remove_and_wait, the executor, the round rules) follow sim.protocol in mrgpd.sim.world,
# mrgpd.sim.execution and mrgpd.eval.trials. Our frame: the table top at z = 0, the workspace
# centred on the origin; GIGA's: the workspace's corner at the origin, the table at z = 0.05.
# The Panda hand's meshes from pybullet_data; the sampler's boxes in the same file enclose them.
gripper: panda_mesh
camera:
  # src/vgn/simulation.py ClutterRemovalSim.__init__: 640 x 480, fx = fy = 540, centre (320, 240),
  # near 0.1, far 2.0 (the intrinsics are our defaults already).
  near: 0.1
  far: 2.0
  # acquire_tsdf with sideview: one view on a sphere of radius 2 x size = 0.6 m around the point
  # (size/2, size/2, size/3), i.e. 5 cm above the table's centre, theta = pi/3 from vertical,
  # phi = -pi/2, the same for every view of every round.
  polar_deg: 60.0
  distance: 0.6
  azimuth_deg: -90.0
  azimuth_draw: fixed
  target_height: 0.05
  randomize_view: false
  # src/vgn/utils/misc.py apply_dex_noise (add_noise "dex"): Gamma(1000, 0.001) per image, then with
  # probability 0.5 N(0, 0.005) on a grid 4 x coarser, zoomed up with scipy's order-1 (bilinear).
  noise: gamma
  gamma_shape: 1000.0
  gp_rate: 0.5
  gp_sigma: 0.005
  gp_scale: 4.0
  gp_interpolation: bilinear
sim:
  protocol: giga
  time_step: 0.004166666666666667   # btsim.py BtWorld: dt = 1/240, 150 solver iterations
  solver_iterations: 150
  workspace_size: 0.3               # ClutterRemovalSim: size = 6 x finger_depth
  # generate_pile_scene: dropped from 0.2 m above the table into box.urdf placed at (0.02, 0.02)
  # at scale 1.3 (a 0.26 m box centred on the workspace, read from that placement: not checked
  # against box.urdf itself), scaled U(0.8, 1.0).
  drop_height: 0.2
  pile_box_size: 0.26
  object_scale_pile: [0.8, 1.0]
  # generate_packed_scene: max_attempts = 12 for the whole scene, x, y ~ U(0.08, 0.22) (0.08 inside
  # each side), scaled U(0.7, 0.9).
  packed_attempts: 12
  packed_margin: 0.08
  object_scale_packed: [0.7, 0.9]
  # wait_for_objects_to_rest: timeout 2 s, tol 0.01.
  settle_speed: 0.01
  settle_max_steps: 480
  # execute_grasp: pre-grasp 5 cm back (candidates.approach_distance), retreat 10 cm (straight up
  # beyond 60 degrees from vertical), success above 0.1 x the maximum opening; Gripper.move_tcp_xyz:
  # eef_step 2 mm at 0.1 m/s. No overshoot, no backoff, no hold, no pre-grasp test that fires
  # (see execution.py).
  lift_height: 0.1
  lift_vertical_above_deg: 60.0
  success_min_gap_frac: 0.1
  hand_step: 0.002
  hand_speed: 0.1
  pregrasp_opening: full
  approach_contact: stop
  approach_overshoot: 0.0
  contact_backoff: 0.0
  success_hold_s: 0.0
  pregrasp_check: false
candidates:
  approach_distance: 0.05           # GIGA's pre-grasp offset: the hand starts there, the planner checks that path
descriptors:
  # Not GIGA's: the grasp-image volume the shipped scorer was trained on (derived from
  # configs/gripper/panda.yaml), kept so that the hand change does not change the network's input.
  volume_depth: 0.06
  volume_width: 0.10
  volume_half_height: 0.02
