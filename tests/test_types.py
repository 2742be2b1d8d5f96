import numpy as np
import pytest

from mrgpd.geometry import axis_angle_to_matrix, make_transform
from mrgpd.gripper import GripperGeometry
from mrgpd.types import GraspSet, InstanceMasks, Outcome, poses_from_json


def make_set(n=6, seed=0):
    rng = np.random.default_rng(seed)
    R = axis_angle_to_matrix(rng.normal(size=(n, 3)), rng.uniform(-3, 3, n))
    return GraspSet(make_transform(R, rng.normal(size=(n, 3))), rng.uniform(0.01, 0.08, n),
                    rng.uniform(size=n), np.arange(n) + 1)


def test_indexing_with_numpy_ints_masks_slices_and_arrays():
    g = make_set()
    assert len(g[np.int64(2)]) == 1 and g[np.int64(2)].instance_ids[0] == 3
    assert len(g[2:5]) == 3
    mask = g.scores > 0.5
    assert len(g[mask]) == mask.sum()
    np.testing.assert_array_equal(g[np.array([4, 0])].instance_ids, [5, 1])


def test_no_mutation():
    g = make_set()
    before = g.poses.copy()
    with pytest.raises(ValueError):
        g.poses[0, 0, 0] = 5.0
    with pytest.raises(AttributeError):
        g.scores = np.zeros(6)
    s = g.sorted_by_score()
    g.with_scores(np.zeros(6))
    g.transformed(np.eye(4), "camera")
    np.testing.assert_array_equal(g.poses, before)
    assert np.all(np.diff(s.scores) <= 0)


def test_npz_round_trip(tmp_path):
    g = make_set()
    g.save_npz(tmp_path / "g.npz")
    h = GraspSet.load_npz(tmp_path / "g.npz")
    for a in ("poses", "widths", "scores", "instance_ids"):
        np.testing.assert_array_equal(getattr(g, a), getattr(h, a))
    assert h.frame == g.frame


def test_gpd_and_graspnet_round_trips():
    gripper = GripperGeometry.load("panda")
    g = make_set()
    gpd = g.to_gpd(gripper.base_to_grasp_center)
    # GPD's hand base sits half the finger depth behind our closing-region centre.
    np.testing.assert_allclose(np.linalg.norm(gpd["position"] - g.positions, axis=1), gripper.finger_depth / 2)
    np.testing.assert_allclose(np.cross(gpd["approach"], gpd["binormal"]), gpd["axis"], atol=1e-12)
    back = GraspSet.from_gpd(gpd, gripper.base_to_grasp_center)
    np.testing.assert_allclose(back.poses, g.poses, atol=1e-12)

    arr = g.to_graspnet_array(gripper.finger_depth, gripper.hand_height)
    assert arr.shape == (6, 17)
    R_gn = arr[:, 4:13].reshape(-1, 3, 3)
    np.testing.assert_allclose(R_gn[:, :, 0], g.approaches)
    back = GraspSet.from_graspnet_array(arr, gripper.finger_depth)
    np.testing.assert_allclose(back.poses, g.poses, atol=1e-12)
    np.testing.assert_array_equal(back.instance_ids, g.instance_ids)


def test_json_round_trip_of_poses():
    g = make_set()
    entries = g.to_json_list({1: "box"})
    assert entries[0]["label"] == "box" and set(entries[0]) == {
        "instance_id", "label", "position", "quaternion_xyzw", "width", "score"}
    np.testing.assert_allclose(poses_from_json(entries), g.poses, atol=1e-9)


def test_concatenate_and_empty():
    assert len(GraspSet.concatenate([])) == 0
    g = make_set()
    assert len(GraspSet.concatenate([g, g[:2]])) == 8
    with pytest.raises(ValueError):
        GraspSet.concatenate([g, g.transformed(np.eye(4), "camera")])


def test_instance_masks_id_image_round_trip():
    ids = np.zeros((4, 5), np.uint16)
    ids[0, :2] = 3
    ids[2:, 3:] = 7
    m = InstanceMasks.from_id_image(ids, {3: "box"})
    assert list(m.instance_ids) == [3, 7] and m.labels == ["box", "object"]
    np.testing.assert_array_equal(m.to_id_image(), ids)
    assert len(InstanceMasks.empty(4, 5)) == 0


def test_outcome_rejects_unknown_reason():
    d = Outcome(True, "success", 2, 0.03).to_dict()
    assert d["success"] is True and d["touched"] == [] and d["approach_short_m"] is None
    d = Outcome(False, "slipped", touched=(0, 3), approach_short_m=0.01).to_dict()
    assert d["touched"] == [0, 3] and d["approach_short_m"] == 0.01 and d["width"] is None
    with pytest.raises(ValueError):
        Outcome(False, "exploded")


# ---- converters against hand-written poses ------------------------------------------------
# Ours (docs/FORMATS.md, "Frames"): z = approach, y = closing, x = y cross z, origin at the centre
# of the closing region, finger_depth / 2 back from the fingertips.
# GPD (gpd_ros GraspConfig.msg, gpd Hand): position = "bottom/base center of robot hand" (the
# finger bases), orientation R = [approach binormal axis] as columns, binormal = "hand closing
# direction", axis = "hand axis"; a rotation, so axis = approach x binormal.
# graspnetAPI (GraspGroup array, plot_gripper_pro_max): [score, width, height, depth,
# rotation (3x3, row-major), translation (3), object_id]; rotation columns are the gripper's
# x = approach, y = closing (fingers at -+width/2 along y), z = height axis (x cross y);
# the fingertips are at translation + depth * x.
S3 = np.sqrt(3.0) / 2


def hand_written_grasps():
    """Three grasps at (0.1, 0.2, 0.3): top-down closing along world x; sideways (approach +x)
    closing along world z; tilted 30 degrees towards -y, closing along world x."""
    approach = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -0.5, -S3]])
    closing = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    # x = y cross z, worked by hand: (1,0,0)x(0,0,-1) = (0,1,0); (0,0,1)x(1,0,0) = (0,1,0);
    # (1,0,0)x(0,-1/2,-s3) = (0, s3, -1/2).
    x = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, S3, -0.5]])
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = x, closing, approach
    poses[:, :3, 3] = [0.1, 0.2, 0.3]
    return GraspSet(poses, [0.04, 0.05, 0.06], [0.9, 0.5, 0.1], [3, 1, 2]), approach, closing


def test_to_gpd_matches_gpds_convention_by_hand():
    g, approach, closing = hand_written_grasps()
    gpd = g.to_gpd(0.025)
    # GPD's axis = approach x binormal, by hand: (0,0,-1)x(1,0,0) = (0,-1,0);
    # (1,0,0)x(0,0,1) = (0,-1,0); (0,-1/2,-s3)x(1,0,0) = (0, -s3, 1/2).
    axis = np.array([[0.0, -1.0, 0.0], [0.0, -1.0, 0.0], [0.0, -S3, 0.5]])
    np.testing.assert_allclose(gpd["approach"], approach, atol=1e-15)
    np.testing.assert_allclose(gpd["binormal"], closing, atol=1e-15)
    np.testing.assert_allclose(gpd["axis"], axis, atol=1e-15)
    # The base is 2.5 cm back along the approach: above a top-down grasp, at -x of a sideways one.
    base = np.array([[0.1, 0.2, 0.325], [0.075, 0.2, 0.3], [0.1, 0.2125, 0.3 + 0.025 * S3]])
    np.testing.assert_allclose(gpd["position"], base, atol=1e-15)
    np.testing.assert_array_equal(gpd["width"], [0.04, 0.05, 0.06])
    np.testing.assert_array_equal(gpd["score"], [0.9, 0.5, 0.1])
    frames = np.stack([gpd["approach"], gpd["binormal"], gpd["axis"]], axis=2)
    np.testing.assert_allclose(np.linalg.det(frames), 1.0, atol=1e-12)     # right-handed
    # From a GPD grasp written by hand: base at (0, 0, 0.2) above, approach down, closing along y,
    # axis = (0,0,-1) x (0,1,0) = (1,0,0); ours: x = -axis, and the centre 2.5 cm below the base.
    hand = {"position": [[0.0, 0.0, 0.2]], "approach": [[0.0, 0.0, -1.0]], "binormal": [[0.0, 1.0, 0.0]],
            "axis": [[1.0, 0.0, 0.0]], "width": [0.03], "score": [0.7]}
    ours = GraspSet.from_gpd(hand, 0.025)
    expected = np.array([[-1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.175], [0, 0, 0, 1.0]])
    np.testing.assert_allclose(ours.poses[0], expected, atol=1e-15)
    assert ours.widths[0] == 0.03 and ours.scores[0] == 0.7
    assert np.linalg.det(ours.poses[0, :3, :3]) == pytest.approx(1.0)


def test_to_graspnet_array_matches_graspnets_convention_by_hand():
    g, _, _ = hand_written_grasps()
    arr = g.to_graspnet_array(finger_depth=0.05, hand_height=0.02)
    # Rotation columns (approach, closing, approach x closing); written out row by row.
    rot = np.array([
        [[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]],   # columns (0,0,-1), (1,0,0), (0,-1,0)
        [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],    # columns (1,0,0), (0,0,1), (0,-1,0)
        [[0.0, 1.0, 0.0], [-0.5, 0.0, -S3], [-S3, 0.0, 0.5]],    # columns (0,-1/2,-s3), (1,0,0), (0,-s3,1/2)
    ])
    expected = np.zeros((3, 17))
    expected[:, 0] = [0.9, 0.5, 0.1]              # score
    expected[:, 1] = [0.04, 0.05, 0.06]           # width
    expected[:, 2] = 0.02                         # height
    expected[:, 3] = 0.025                        # depth: the fingertips 2.5 cm beyond the translation
    expected[:, 4:13] = rot.reshape(3, 9)         # row-major: graspnetAPI reshapes [:, 4:13] to (3, 3)
    expected[:, 13:16] = [0.1, 0.2, 0.3]          # translation: our centre, 2.5 cm back from the tips
    expected[:, 16] = [3, 1, 2]                   # object id
    np.testing.assert_allclose(arr, expected, atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(arr[:, 4:13].reshape(-1, 3, 3)), 1.0, atol=1e-12)


def test_from_graspnet_array_keeps_the_fingertips_at_another_depth():
    # A graspnet grasp written by hand: translation (0, 0, 0.1), approach down (x = (0,0,-1)),
    # closing along world y, depth 1 cm: its fingertips are at z = 0.09.
    row = np.zeros(17)
    row[:4] = [0.8, 0.03, 0.02, 0.01]
    row[4:13] = np.ravel([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # columns (0,0,-1), (0,1,0), (1,0,0)
    row[13:16] = [0.0, 0.0, 0.1]
    row[16] = 7
    g = GraspSet.from_graspnet_array(row[None], finger_depth=0.05)
    # Ours: approach (0,0,-1), closing (0,1,0), x = y cross z = (-1,0,0); centre 2.5 cm back from
    # the tips at z = 0.09, so z = 0.115 (1.5 cm above graspnet's translation).
    expected = np.array([[-1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.115], [0, 0, 0, 1.0]])
    np.testing.assert_allclose(g.poses[0], expected, atol=1e-15)
    assert (g.widths[0], g.scores[0], g.instance_ids[0]) == (0.03, 0.8, 7)
    assert np.linalg.det(g.poses[0, :3, :3]) == pytest.approx(1.0)
    # Back out: the same tips, now at depth = finger_depth / 2 from our centre.
    back = g.to_graspnet_array(0.05, 0.02)[0]
    np.testing.assert_allclose(back[4:13], row[4:13], atol=1e-15)
    np.testing.assert_allclose(back[13:16] + back[3] * back[[4, 7, 10]], [0.0, 0.0, 0.09], atol=1e-15)
