# A generic parallel-jaw gripper: copy this file, set your hand's numbers, and pass it with
# `--gripper my_hand.yaml`. Axes (docs/FORMATS.md, "Frames"): z = approach, y = closing direction,
# x = y cross z, origin = centre of the closing region (midway between the pads, finger_depth / 2
# back from the fingertips). Every length in metres.
name: generic
max_width: 0.100          # largest opening between the pads
min_width: 0.002          # smallest width a candidate may report
finger_depth: 0.040       # pad length along the approach
finger_thickness: 0.010   # each finger along the closing direction
hand_height: 0.020        # pad width along x
palm_depth: 0.030         # palm thickness behind the finger bases (the sampler and simulator check it)
palm_height: 0.040        # palm extent along x
base_to_grasp_center: 0.020   # must equal finger_depth / 2
mass_kg: 0.8              # the simulated hand
finger_force_n: 40.0      # N, the simulated squeeze
finger_friction: 1.0
# Tool frames. Left out, the flange sits right behind the palm (z = -(finger_depth / 2 +
# palm_depth)) with our axes, and the TCP at the grasp origin. Give your own as
#   flange_xyz: [x, y, z]      # the flange origin in the grasp frame
#   flange_rpy: [r, p, y]      # its axes, URDF roll-pitch-yaw in radians
# and the same for tcp_xyz / tcp_rpy.
joint_names: [left_finger_joint, right_finger_joint]   # two prismatic joints, each half the opening
