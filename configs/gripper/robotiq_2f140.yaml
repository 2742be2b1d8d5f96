# Robotiq 2F-140 adaptive gripper, used as a parallel jaw (fingertip grasps). Axes and fields
# as configs/gripper/panda.yaml.
# From Robotiq's public 2F-140 specification: stroke 140 mm, grip force 10-125 N, mass 1.0 kg.
# ESTIMATES (no drawing at hand to check them against): the pad length (finger_depth) and width
# (hand_height), the finger thickness, the palm box, and the flange-to-fingertip distance
# (about 0.23 m with the coupling, the fingertips closed). Measure your own before trusting
# the flange pose to a few millimetres.
name: robotiq_2f140
max_width: 0.140          # m, the stroke (spec)
min_width: 0.002
finger_depth: 0.050       # m, pad length along the approach (estimate)
finger_thickness: 0.012   # m (estimate)
hand_height: 0.027        # m, pad width along x (estimate)
palm_depth: 0.030         # m (estimate)
palm_height: 0.060        # m (estimate)
base_to_grasp_center: 0.025   # = finger_depth / 2
mass_kg: 1.0              # spec
finger_force_n: 60.0      # N, simulated; inside the spec's 10-125 N
finger_friction: 1.0
# Flange: 0.23 m behind the fingertips (estimate): z = 0.025 - 0.23 = -0.205.
flange_xyz: [0.0, 0.0, -0.205]
flange_rpy: [0.0, 0.0, 0.0]
tcp_xyz: [0.0, 0.0, 0.0]
tcp_rpy: [0.0, 0.0, 0.0]
joint_names: [finger_joint]   # revolute in robotiq_description: map the opening (m) to its angle
