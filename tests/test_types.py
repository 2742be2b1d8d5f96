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
