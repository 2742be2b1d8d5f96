# Franka Hand (Panda), today's default: stroke 0.080 m (each finger 0.040 m, franka_description
# finger joint limit 0.04), continuous grip force 70 N (Franka datasheet). The one geometry
# file that both the simulator (mrgpd.sim.hand) and the grasp sampler (mrgpd.candidates) read.
# Grasp frame (docs/FORMATS.md): z = approach, y = closing direction,
# x = y cross z, origin = centre of the closing region.
name: panda
max_width: 0.080          # m, largest opening between the finger pads
min_width: 0.002          # m, smallest width a candidate may report
finger_depth: 0.050       # m, finger length along the approach (z)
finger_thickness: 0.010   # m, each finger along the closing direction (y)
hand_height: 0.020        # m, finger extent along x (GPD's "hand height")
palm_depth: 0.030         # m, palm thickness along z, behind the finger bases
palm_height: 0.040        # m, palm extent along x
# Offset from the hand base (GPD's position: the palm face, where the fingers
# start) to the grasp-frame origin, along +z. Equal to finger_depth / 2.
base_to_grasp_center: 0.025
# Simulation of the hand.
mass_kg: 0.8
finger_force_n: 40.0
finger_friction: 1.0
# Tool frames in the grasp frame (origin in m, URDF roll-pitch-yaw in rad). Public values:
# Franka's panda_hand URDF (franka_description) mounts the hand on the flange (panda_link8)
# rotated -45 deg about z (panda_hand_joint rpy 0 0 -0.785398), the finger joints 0.0584 m
# from the flange, and the TCP (panda_hand_tcp, libfranka's default F_T_EE) 0.1034 m from it.
# The hand frame's axes are ours (z approach, y the fingers' motion). Our finger base is the
# palm face, finger_depth / 2 = 0.025 behind the grasp origin, so the flange is at
# z = -(0.025 + 0.0584) = -0.0834 and the TCP at -0.0834 + 0.1034 = +0.020 (5 mm short of our
# modelled fingertips; the real finger is about 0.054 m long, ours 0.050: an estimate).
# Our palm box (0.030 deep) is thinner than the real hand body (0.0584): the sampler's check
# is today's, unchanged.
flange_xyz: [0.0, 0.0, -0.0834]
flange_rpy: [0.0, 0.0, 0.785398163]
tcp_xyz: [0.0, 0.0, 0.020]
tcp_rpy: [0.0, 0.0, 0.0]
joint_names: [panda_finger_joint1, panda_finger_joint2]
