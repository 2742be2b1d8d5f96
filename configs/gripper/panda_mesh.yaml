# The Franka Panda hand as GIGA/VGN simulate it: the collision meshes of pybullet_data's
# franka_panda (meshes/collision/hand.obj and finger.obj, the ones panda.urdf uses), and the
# sampler's boxes fitted to enclose them (tests/test_sim.py checks the enclosure).
# Grasp frame (docs/FORMATS.md, "Frames"): z = approach, y = closing direction, x = y cross z,
# origin = centre of the closing region. In the Panda hand frame the fingers' joints sit at
# z = 0.0584 (panda.urdf), the fingertips at z = 0.1122 and the palm's front face at z = 0.0660,
# so the fingers stand 4.63 cm out of the palm; the grasp frame is the hand frame moved
# 8.912 cm along z.
name: panda_mesh
max_width: 0.080          # m, 2 x the finger joints' 0.04 upper limit (GIGA: max_opening_width)
min_width: 0.002          # m, smallest width a candidate may report
finger_depth: 0.0463      # m, fingertips to the palm's front face
finger_thickness: 0.0266  # m, pad to the outer side of the finger's base (mesh y 0 .. 0.0264)
hand_height: 0.0210       # m, finger extent along x (mesh x +-0.0105)
palm_depth: 0.0919        # m, palm's front face to its back (mesh z -0.0259 .. 0.0660)
palm_height: 0.0633       # m, palm extent along x (mesh x +-0.0316)
palm_width: 0.2080        # m, palm extent along the closing direction (mesh y -0.1040 .. 0.1004)
base_to_grasp_center: 0.02315
# Simulation of the hand.
mass_kg: 0.81             # panda.urdf's panda_hand
finger_force_n: 20.0      # N, the finger joints' effort limit in panda.urdf
finger_friction: 1.0      # panda.urdf's fingers' lateral_friction
collision_meshes:
  palm:
    file: pybullet_data:franka_panda/meshes/collision/hand.obj
    position: [0.0, 0.0, -0.08912]
  finger:
    file: pybullet_data:franka_panda/meshes/collision/finger.obj
    # The mesh's pad lies at y = -0.00013; 0.14 mm more puts it on the box's inner face.
    position: [0.0, 0.00014, -0.03072]
