# Panda-like parallel-jaw hand: the one geometry file that both the simulator
# (mrgpd.sim.hand) and the grasp sampler (mrgpd.candidates) read.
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
