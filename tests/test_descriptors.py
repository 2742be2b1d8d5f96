import numpy as np
import pytest

from mrgpd.errors import InputError
from mrgpd.geometry import make_transform
from mrgpd.gripper import GripperGeometry
from mrgpd.descriptors import grasp_images, image_volume
from mrgpd.descriptors.grasp_images import _dilate3, _dilate3_stack, points_in_hand_boxes
from mrgpd.types import GraspSet

from grasp_fixtures import BOX, R_DOWN, VIEWPOINT, air_grasp, box_cloud, good_grasp

GRIPPER = GripperGeometry.load("panda")


def grasp_set(*grasps):
    return GraspSet(np.stack([g[0] for g in grasps]), [g[1] for g in grasps])


def test_volume_defaults_are_gpds_for_the_panda_hand():
    depth, width, half_h = image_volume(GRIPPER)
    assert (depth, width, half_h) == pytest.approx((0.06, 0.10, 0.02))


@pytest.mark.parametrize("channels", [15, 3])
def test_shape_dtype_and_range(channels):
    points, normals = box_cloud()
    gs = grasp_set(good_grasp(), air_grasp())
    img = grasp_images(points, normals, gs, GRIPPER, 60, channels, viewpoint=VIEWPOINT)
    assert img.shape == (2, channels, 60, 60) and img.dtype == np.float32
    assert img.min() >= 0.0 and img.max() <= 1.0 and img[0].max() > 0.5
    img8 = grasp_images(points, normals, gs, GRIPPER, 60, channels, viewpoint=VIEWPOINT, dtype=np.uint8)
    assert img8.dtype == np.uint8
    np.testing.assert_allclose(img8.astype(np.float32) / 255, img, atol=1e-6)


def test_other_image_size():
    points, normals = box_cloud()
    img = grasp_images(points, normals, grasp_set(good_grasp()), GRIPPER, 32, 15, viewpoint=VIEWPOINT)
    assert img.shape == (1, 15, 32, 32)


def test_empty_grasp_set_and_empty_cloud():
    points, normals = box_cloud()
    assert grasp_images(points, normals, GraspSet.empty(), GRIPPER).shape == (0, 15, 60, 60)
    assert grasp_images(points, normals, GraspSet.empty(), GRIPPER, channels=3).shape == (0, 3, 60, 60)
    img = grasp_images(np.zeros((0, 3)), np.zeros((0, 3)), grasp_set(good_grasp()), GRIPPER)
    assert img.shape == (1, 15, 60, 60) and not img.any()


def test_images_change_when_the_hand_rotates_about_its_approach():
    points, normals = box_cloud()
    T, w = good_grasp()
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])   # 90 degrees about the approach
    T_rot = make_transform(T[:3, :3] @ Rz, T[:3, 3])
    T_far = make_transform(T[:3, :3], T[:3, 3] + [0.0, 0.0, 0.03])       # pulled 3 cm back up
    img = grasp_images(points, normals, grasp_set((T, w), (T_rot, w), (T_far, w)), GRIPPER, viewpoint=VIEWPOINT)
    assert np.abs(img[0] - img[1]).mean() > 0.01
    assert np.abs(img[0] - img[2]).mean() > 0.01


def test_box_faces_land_where_the_fingers_close():
    """Top-down across a 5 cm box: in view 0 (rows = approach, columns = closing) the side faces
    sit 2.5 cm either side of the centre of the 10 cm wide image, with normals along the closing axis."""
    points, normals = box_cloud(visible_only=False, table=False)
    img = grasp_images(points, normals, grasp_set(good_grasp()), GRIPPER, viewpoint=VIEWPOINT)[0]
    n_closing = img[1]                                  # view 0, |n_c|
    cols = np.flatnonzero(n_closing.max(axis=0) > 0.9)
    expected = np.array([60 * (0.5 - 0.25), 60 * (0.5 + 0.25)])
    assert cols.min() == pytest.approx(expected[0], abs=2) and cols.max() == pytest.approx(expected[1], abs=2)
    # The top face (normal along the approach) is 5 mm behind the grasp centre along the approach:
    # a = (-0.005 + finger_depth / 2) / volume_depth, drawn bottom-up.
    n_approach = img[0]
    rows = np.flatnonzero(n_approach.max(axis=1) > 0.9)
    top_row = 60 - 1 - int((-0.005 + 0.025) / 0.06 * 60)
    assert rows.size and abs(int(np.median(rows)) - top_row) <= 2


def test_occluded_space_behind_the_top_face():
    """Seen from above, the inside of the box is occluded: the view along the approach (view 1) is
    mostly occluded between the side faces; the same grasp over bare table has no occlusion."""
    points, normals = box_cloud()
    img = grasp_images(points, normals, grasp_set(good_grasp(), air_grasp()), GRIPPER, viewpoint=VIEWPOINT)
    occ_box, occ_air = img[0, 9], img[1, 9]
    assert occ_box[20:40, 22:38].mean() > 0.3
    assert occ_air[:, 20:40].mean() < occ_box[20:40, 22:38].mean() / 3


def test_nan_points_are_dropped_and_missing_normals_are_an_error():
    points, normals = box_cloud()
    gs = grasp_set(good_grasp())
    ref = grasp_images(points, normals, gs, GRIPPER, viewpoint=VIEWPOINT)
    bad = np.concatenate([points, [[np.nan, 0.0, 0.0]]])
    bad_n = np.concatenate([normals, [[0.0, 0.0, 1.0]]])
    np.testing.assert_array_equal(grasp_images(bad, bad_n, gs, GRIPPER, viewpoint=VIEWPOINT), ref)
    with pytest.raises(InputError, match="normals"):
        grasp_images(points, None, gs, GRIPPER)
    with pytest.raises(InputError, match="channels"):
        grasp_images(points, normals, gs, GRIPPER, channels=7)


def test_points_in_hand_boxes_matches_a_direct_test():
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.1, 0.1, (2000, 3))
    q = rng.normal(size=(5, 3, 3))
    R = np.linalg.qr(q)[0] * np.sign(np.linalg.det(np.linalg.qr(q)[0]))[:, None, None]
    poses = make_transform(R, rng.uniform(-0.02, 0.02, (5, 3)))
    lower, extent = np.array([-0.02, -0.04, -0.01]), np.array([0.05, 0.08, 0.02])
    g, p, unit = points_in_hand_boxes(points, poses, lower, extent)
    local = np.einsum("nij,nki->nkj", R, points[None] - poses[:, None, :3, 3])[..., ::-1]   # (a, c, h)
    u = (local - lower) / extent
    inside = np.all((u >= 0) & (u < 1), axis=2)
    assert len(g) == inside.sum()
    np.testing.assert_allclose(unit, u[g, p], atol=1e-5)


def test_stack_dilation_keeps_images_apart():
    rng = np.random.default_rng(1)
    img = ((rng.random((4, 3, 9, 7)) < 0.1) * rng.integers(1, 255, (4, 3, 9, 7))).astype(np.uint8)
    np.testing.assert_array_equal(_dilate3_stack(img), _dilate3(img))


def test_three_channel_image_is_view_zero_normals_of_the_fifteen():
    points, normals = box_cloud()
    gs = grasp_set(good_grasp(), air_grasp())
    img15 = grasp_images(points, normals, gs, GRIPPER, channels=15, viewpoint=VIEWPOINT, dtype=np.uint8)
    img3 = grasp_images(points, normals, gs, GRIPPER, channels=3, viewpoint=VIEWPOINT, dtype=np.uint8)
    np.testing.assert_array_equal(img3, img15[:, :3])
