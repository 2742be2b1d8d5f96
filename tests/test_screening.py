import numpy as np
import pytest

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


# ---- each rule on a scene that passes it and one that fails it --------------------------
# Top-down grasp at (0, 0, 0.04), 5 cm open: its closing region is |x| <= 1 cm (hand height),
# |y| <= 2.5 cm (half the opening), z in [1.5, 6.5] cm (finger depth 5 cm); the +y finger spans
# y in [2.5, 3.5] cm, and on the way in (approach_distance 5 cm back) z up to 11.5 cm.

def line_of_points(n, z=0.04):
    return np.c_[np.zeros(n), np.linspace(-0.02, 0.02, n), np.full(n, z)]


def test_iou_i_alone_keeps_a_grasp_mostly_on_its_target_and_drops_one_mostly_on_the_table():
    g = make_set([grasp(0.0)])
    cfg = ScreeningConfig()
    for n_target, n_table, kept in ((8, 2, True), (6, 4, False)):
        points = line_of_points(n_target + n_table)
        ids = np.r_[np.ones(n_target, int), np.zeros(n_table, int)]   # 0: background, no other instance
        res = screen_candidates(g, points, ids, GRIPPER, cfg)
        assert res.target_fraction[0] == pytest.approx(n_target / (n_target + n_table))   # 0.8 / 0.6
        assert res.other_fraction[0] == 0.0 and not res.finger_hits_other[0]
        assert res.keep[0] == kept
    # It is the iou_i threshold that decides: at 0.5 the 0.6 grasp passes.
    res = screen_candidates(g, points, ids, GRIPPER, ScreeningConfig(iou_i=0.5))
    assert res.keep[0]


def test_a_finger_sweeping_through_a_neighbour_on_the_way_in_is_dropped():
    g = make_set([grasp(0.0)])
    target = line_of_points(20)
    for z_neighbour, hit in ((0.09, True), (0.125, False)):
        # Above the closed +y finger (which ends at z = 6.5 cm), out of the closing region:
        # inside the swept finger at 9 cm, beyond its 11.5 cm reach at 12.5 cm.
        neighbour = np.array([[0.0, 0.03, z_neighbour], [0.005, 0.032, z_neighbour]])
        points = np.concatenate([target, neighbour])
        ids = np.r_[np.ones(20, int), [2, 2]]
        res = screen_candidates(g, points, ids, GRIPPER, ScreeningConfig(), approach_distance=0.05)
        assert res.target_fraction[0] == 1.0 and res.other_fraction[0] == 0.0
        assert res.finger_hits_other[0] == hit and res.keep[0] == (not hit)
    # Without an approach (the fingers only where they close), the 9 cm neighbour is clear.
    points = np.concatenate([target, [[0.0, 0.03, 0.09]]])
    res = screen_candidates(g, points, np.r_[np.ones(20, int), 2], GRIPPER, ScreeningConfig(), approach_distance=0.0)
    assert res.keep[0]


def closing_region_labels(grasps, points, labels, gripper):
    """Per grasp, the set of instance labels (> 0) among `points` in its closing region at its
    width (worked here: local = R^T (p - t), |x| <= hand height / 2, |y| <= width / 2,
    |z| <= finger depth / 2)."""
    out = []
    for T, w in zip(grasps.poses, grasps.widths):
        local = (points - T[:3, 3]) @ T[:3, :3]
        inside = ((np.abs(local[:, 0]) <= gripper.hand_height / 2) & (np.abs(local[:, 1]) <= w / 2)
                  & (np.abs(local[:, 2]) <= gripper.finger_depth / 2))
        ids, counts = np.unique(labels[inside], return_counts=True)
        out.append({int(i): int(c) for i, c in zip(ids, counts) if i > 0})
    return out


def test_screening_off_in_the_pipeline_keeps_what_screening_on_drops():
    """The shipped packed scene with each object's mask split in two (left and right half): a
    candidate on one half that closes on the other has >= 10 % of another instance's points in
    its closing region. With screening on none is left (the rest pass: the true masks would pass
    every candidate); with it off the same seeded candidates all stay, such ones among them."""
    from pathlib import Path

    from mrgpd import io
    from mrgpd.config import load_config
    from mrgpd.pipeline import GraspPipeline
    from mrgpd.segmentation.oracle import OracleSegmenter

    class SplitsEachObject(OracleSegmenter):
        def segment(self, frame):
            m = super().segment(frame)
            halves = []
            for mask in m.masks:
                cols = np.flatnonzero(mask.any(axis=0))
                left = mask.copy()
                left[:, (cols.min() + cols.max()) // 2:] = False
                halves += [left, mask & ~left]
            labels = [label for label in m.labels for _ in range(2)]
            return InstanceMasks(np.stack(halves), np.arange(1, len(halves) + 1), labels, np.ones(len(halves)))

    frame = io.read_scene(Path(__file__).parent / "fixtures" / "scene_packed")
    fast = ["segmentation.kind=oracle", "scoring.kind=antipodal", "candidates.num_samples=60"]
    on = GraspPipeline(load_config(None, fast), segmenter=SplitsEachObject()).run(frame)
    off = GraspPipeline(load_config(None, fast + ["screening.enabled=false"]), segmenter=SplitsEachObject()).run(frame)
    halves = SplitsEachObject().segment(frame).to_id_image().reshape(-1)
    labels = halves[on.scene.pixel_index].astype(int)                 # each point's half
    assert np.array_equal(off.scene.points, on.scene.points)
    in_on = closing_region_labels(on.candidates, on.scene.points, labels, GRIPPER)
    in_off = closing_region_labels(off.candidates, off.scene.points, labels, GRIPPER)

    def on_two(d, iid):  # another half holds 10 % or more of the closing region's object points
        total = sum(d.values())
        return any(c >= 0.1 * total for i, c in d.items() if i != iid)

    assert len(off.candidates) > len(on.candidates) > 0
    off_poses = {p.tobytes() for p in off.candidates.poses}
    assert all(p.tobytes() in off_poses for p in on.candidates.poses)   # off drops nothing on keeps
    assert sum(on_two(d, i) for d, i in zip(in_off, off.candidates.instance_ids)) > 0
    assert not any(on_two(d, i) for d, i in zip(in_on, on.candidates.instance_ids))
