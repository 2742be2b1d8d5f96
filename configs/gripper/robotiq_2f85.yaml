# Robotiq 2F-85 adaptive gripper, used as a parallel jaw (fingertip grasps; its encompassing
# mode is not modelled). Axes and fields as configs/gripper/panda.yaml.
# From Robotiq's public 2F-85 specification: stroke 85 mm, grip force 20-235 N, mass 0.925 kg.
# ESTIMATES (no drawing at hand to check them against): the pad length (finger_depth) and width
# (hand_height), the finger thickness, the palm box, and the flange-to-fingertip distance
# (about 0.163 m with the coupling, the fingertips closed). Measure your own before trusting
# the flange pose to a few millimetres.
name: robotiq_2f85
max_width: 0.085          # m, the stroke (spec)
min_width: 0.002
finger_depth: 0.038       # m, pad length along the approach (estimate)
finger_thickness: 0.012   # m, finger with its pad along the closing direction (estimate)
hand_height: 0.022        # m, pad width along x (estimate)
palm_depth: 0.030         # m, the part of the body the sampler checks, behind the finger bases (estimate)
palm_height: 0.060        # m, body extent along x (estimate)
base_to_grasp_center: 0.019   # = finger_depth / 2
mass_kg: 0.925            # spec
finger_force_n: 60.0      # N, simulated; inside the spec's 20-235 N
finger_friction: 1.0
# Flange (the robot's tool flange, the coupling's face): 0.163 m behind the fingertips (estimate),
# the fingertips finger_depth / 2 ahead of the grasp origin: z = 0.019 - 0.163 = -0.144. The
# closing direction along the flange's y is a mounting choice: turn flange_rpy's yaw to match yours.
flange_xyz: [0.0, 0.0, -0.144]
flange_rpy: [0.0, 0.0, 0.0]
tcp_xyz: [0.0, 0.0, 0.0]  # the pad centre, where Robotiq's URCap puts its TCP (estimate)
tcp_rpy: [0.0, 0.0, 0.0]
# The 2F-85's one actuated joint (ros-industrial robotiq_description) is revolute (0-0.8 rad);
# grasp_posture reports the opening in metres: map it to the joint angle in your cell.
joint_names: [finger_joint]
