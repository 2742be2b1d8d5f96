import numpy as np

from mrgpd.config import ScreeningConfig
from mrgpd.geometry import make_transform
from mrgpd.gripper import GripperGeometry
from mrgpd.screening import assign_nearest_object, label_points, screen_candidates, select_best_per_target
from mrgpd.types import GraspSet, InstanceMasks, ObjectCloud

GRIPPER = GripperGeometry.load("panda")
# Top-down grasp frame: approach -z (down), closing along world y.
R_DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])


def box_points(centre, size, step=0.004):
    xs, ys, zs = (np.arange(-s / 2, s / 2 + 1e-9, step) for s in size)
    g = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1).reshape(-1, 3)
    return g + np.asarray(centre)


def two_boxes():
    """Box 1 (4 cm wide in y) at the origin; box 2 just beside it along +y."""
    a = box_points([0.0, 0.0, 0.03], [0.03, 0.04, 0.06])
    b = box_points([0.0, 0.065, 0.03], [0.03, 0.04, 0.06])
    points = np.concatenate([a, b])
    ids = np.r_[np.ones(len(a), int), np.full(len(b), 2)]
    return points, ids


def grasp(y, width=0.05, score=1.0, iid=1):
    return make_transform(R_DOWN, [0.0, y, 0.04]), width, score, iid


def make_set(rows):
    poses, widths, scores, ids = zip(*rows)
    return GraspSet(np.stack(poses), widths, scores, ids)


def test_keeps_grasp_on_isolated_object_and_drops_one_whose_finger_crosses_neighbour():
    points, ids = two_boxes()
    # Centred on box 1: fingers at y = +-(0.025+0.005) clear box 2 (starting at y = 0.045).
    # Shifted by +1.5 cm with a 6 cm opening: the +y finger (y ~ 0.05..0.06) sits inside box 2.
    g = make_set([grasp(0.0), grasp(0.015, width=0.06)])
    res = screen_candidates(g, points, ids, GRIPPER, ScreeningConfig())
    assert res.keep[0] and res.target_fraction[0] > 0.99 and not res.finger_hits_other[0]
    assert not res.keep[1] and res.finger_hits_other[1]


def test_grasp_whose_closing_region_holds_two_objects_is_dropped():
    points, ids = two_boxes()
    # Centred between the boxes with the full 8 cm opening: both objects in the closing region.
    g = make_set([grasp(0.0325, width=0.08)])
    res = screen_candidates(g, points, ids, GRIPPER, ScreeningConfig())
    assert res.other_fraction[0] > 0.1 and not res.keep[0]


def test_no_screening_assigns_nearest_object_and_best_per_target():
    points, ids = two_boxes()
    objects = [ObjectCloud(i, f"o{i}", points[ids == i], None, np.full((ids == i).sum(), -1)) for i in (1, 2)]
    g = make_set([grasp(0.0, score=0.2, iid=0), grasp(0.06, score=0.9, iid=0), grasp(0.005, score=0.5, iid=0)])
    g = assign_nearest_object(g, objects)
    np.testing.assert_array_equal(g.instance_ids, [1, 2, 1])
    best, preferred = select_best_per_target(g)
    np.testing.assert_array_equal(best.instance_ids, [2, 1])
    np.testing.assert_allclose(best.scores, [0.9, 0.5])
    assert not preferred.any()
    # A preferred (depth-tolerant) grasp goes first within its target and across targets.
    best, preferred = select_best_per_target(g, prefer=np.array([True, False, False]))
    np.testing.assert_array_equal(best.instance_ids, [1, 2])
    np.testing.assert_allclose(best.scores, [0.2, 0.9])
    np.testing.assert_array_equal(preferred, [True, False])


def test_label_points_from_masks_and_empty_inputs():
    ids_img = np.zeros((3, 4), np.uint16)
    ids_img[1, 2] = 5
    masks = InstanceMasks.from_id_image(ids_img)
    np.testing.assert_array_equal(label_points(np.array([6, 0, -1]), masks), [5, 0, 0])
    res = screen_candidates(GraspSet.empty(), np.zeros((0, 3)), np.zeros(0, int), GRIPPER, ScreeningConfig())
    assert res.keep.shape == (0,)
    assert len(select_best_per_target(GraspSet.empty())[0]) == 0
