"""`detect --vis`: grasps numbered on the image without overlap, and a legend panel beside it."""
from __future__ import annotations

import numpy as np

from mrgpd.geometry import CameraIntrinsics
from mrgpd.gripper import GripperGeometry
from mrgpd.types import GraspSet, InstanceMasks, RGBDFrame
from mrgpd.colours import score_rgb
from mrgpd.vis import boxes_overlap, draw_scene, draw_scene_layout, place_labels

H, W = 120, 160


def _frame() -> RGBDFrame:
    """A grey 160 x 120 view; the camera is the world frame (looking along +z)."""
    return RGBDFrame(color=np.full((H, W, 3), 120, np.uint8), depth_m=np.full((H, W), 0.5, np.float32),
                     intrinsics=CameraIntrinsics(W, H, 150.0, 150.0, W / 2, H / 2), T_world_camera=np.eye(4))


def _pile(n_grasps: int = 12) -> tuple[InstanceMasks, GraspSet]:
    """Three overlapping masks in the middle and `n_grasps` grasps on nearly the same spot (a pile)."""
    yy, xx = np.mgrid[:H, :W]
    masks = np.stack([(xx - 80 - 6 * k) ** 2 + (yy - 60) ** 2 < 400 for k in range(3)])
    poses = np.tile(np.eye(4), (n_grasps, 1, 1))
    poses[:, :3, 3] = [0.0, 0.0, 0.5]
    poses[:, 0, 3] += np.linspace(0, 0.004, n_grasps)       # within a few pixels of each other
    return (InstanceMasks(masks, np.array([1, 2, 3]), ["mug", "bowl", "mug"], np.array([0.9, 0.8, 0.7])),
            GraspSet(poses, np.full(n_grasps, 0.04), np.linspace(0.97, 0.2, n_grasps), np.arange(n_grasps) % 3 + 1))


def _disjoint(boxes: np.ndarray) -> bool:
    o = boxes_overlap(boxes, boxes)
    np.fill_diagonal(o, False)
    return not o.any()


def test_labels_on_a_pile_never_overlap():
    masks, grasps = _pile()
    g = GripperGeometry.load("panda")
    img, layout = draw_scene_layout(_frame(), masks, grasps, g, {1: "mug", 2: "bowl", 3: "mug"})
    numbers, legend = layout["numbers"], layout["legend"]
    assert img.shape[0] == H and img.shape[1] > W and img.dtype == np.uint8
    assert (numbers[:, 0] >= 0).all()                      # every grasp numbered on the image
    assert _disjoint(numbers)
    assert (numbers[:, :2] >= 0).all() and (numbers[:, 2] <= W).all() and (numbers[:, 3] <= H).all()
    # The legend: a heading and a row per object, a heading and a row per grasp, all in the panel.
    assert len(legend) == 1 + 3 + 1 + len(grasps)
    assert _disjoint(legend)
    assert (legend[:, 0] >= W).all() and (legend[:, 2] <= img.shape[1]).all() and (legend[:, 3] <= H).all()
    assert not boxes_overlap(legend, numbers).any()
    # The numbers sit near their grasps (all grasps are within a few pixels of (80, 60)).
    centres = (numbers[:, :2] + numbers[:, 2:]) / 2
    assert np.hypot(*(centres - [80, 60]).T).max() < 60
    np.testing.assert_array_equal(img, draw_scene(_frame(), masks, grasps, g, {1: "mug", 2: "bowl", 3: "mug"}))


def test_a_tall_legend_wraps_into_columns():
    masks, grasps = _pile(40)
    _, layout = draw_scene_layout(_frame(), masks, grasps, GripperGeometry.load("panda"))
    legend = layout["legend"]
    assert len(legend) == 1 + 3 + 1 + 40 and _disjoint(legend) and (legend[:, 3] <= H).all()
    assert len(np.unique(legend[:, 0])) > 1                 # more than one column
    numbers = layout["numbers"]
    assert _disjoint(numbers[numbers[:, 0] >= 0])


def test_place_labels_keeps_apart_and_gives_up_cleanly():
    anchors = np.full((6, 2), 20.0)
    boxes = place_labels(anchors, np.full((6, 2), 10), (40, 40), gap=1)
    assert (boxes[:, 0] >= 0).all() and _disjoint(boxes)
    np.testing.assert_array_equal(boxes[0], [15, 15, 25, 25])  # the first on its anchor
    # Grown by the gap, boxes never touch either.
    grown = boxes + [-1, -1, 1, 1]
    o = boxes_overlap(grown, boxes)
    np.fill_diagonal(o, False)
    assert not o.any()
    # No room for all in a 20 x 20 image: the rest are -1 rows, the placed ones still apart.
    boxes = place_labels(np.full((9, 2), 10.0), np.full((9, 2), 9), (20, 20))
    placed = boxes[boxes[:, 0] >= 0]
    assert 1 <= len(placed) < 9 and _disjoint(placed) and (boxes[boxes[:, 0] < 0] == -1).all()


def test_grasp_colour_is_absolute():
    _, grasps = _pile(3)
    assert (score_rgb([0.967, 0.1])[0] == score_rgb([0.967, 0.99])[0]).all()
    r, g, b = score_rgb([0.967])[0].astype(int)
    assert g > 1.5 * r and g > 1.5 * b
    # In the picture: the best grasp's outline and legend swatch are its score's colour.
    img, layout = draw_scene_layout(_frame(), None, grasps[:1], GripperGeometry.load("panda"))
    colour = score_rgb(grasps.scores[:1])[0]
    assert (img[:, :W] == colour).all(axis=-1).any()
    x0, y0, _, y1 = layout["legend"][1]
    swatch = img[y0:y1, x0 - 15:x0 - 5].reshape(-1, 3)
    assert (swatch == colour).all(axis=-1).any()
