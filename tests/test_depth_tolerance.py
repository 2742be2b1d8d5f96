"""Depth tolerance: which grasps survive a range scale error about the camera, executed as planned."""
import dataclasses

import numpy as np
import pytest

from mrgpd.candidates import SceneCollider, depth_tolerant, tolerant_among_best
from mrgpd.candidates.depth_tolerance import range_scale_offsets
from mrgpd.config import CandidatesConfig
from mrgpd.geometry import make_transform
from mrgpd.gripper import GripperGeometry
from mrgpd.types import GraspSet, ObjectCloud

GRIPPER = GripperGeometry.load("panda")
TABLE = np.array([0.0, 0.0, 1.0, 0.0])  # z = 0, normal up
# The camera 0.6 m from the object, 60 degrees from vertical, on the -x side: its line of
# sight to the object runs along +x and down.
CAMERA = np.array([-0.6 * np.sin(np.radians(60)), 0.0, 0.6 * np.cos(np.radians(60))])
# Top-down grasps (approach -z): columns x (finger height), y (closing), z (approach).
R_CLOSE_ALONG_Y = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
R_CLOSE_ALONG_X = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def thin_box():
    """A solid 1 cm (x) by 3 cm (y) by 4 cm (z) box on the table, 2 mm grid."""
    xs, ys, zs = np.arange(-0.005, 0.0051, 0.002), np.arange(-0.015, 0.0151, 0.002), np.arange(0.0, 0.0401, 0.002)
    return np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1).reshape(-1, 3)


def two_grasps():
    """The same top-down grasp on the box twice: closing across its 3 cm side (finger height
    along the line of sight's sideways part) and across its 1 cm side."""
    poses = np.stack([make_transform(R, [0.0, 0.0, 0.03]) for R in (R_CLOSE_ALONG_Y, R_CLOSE_ALONG_X)])
    return GraspSet(poses, [0.03, 0.01], [0.9, 0.8], [1, 1])


# A camera level with the grasps' centres (z = 3 cm), 0.52 m away along -x: the line of sight
# through them is horizontal, so a range scale error moves them across the approach only.
CAMERA_LEVEL = np.array([-0.6 * np.sin(np.radians(60)), 0.0, 0.03])


def test_range_scale_offsets_run_along_the_line_of_sight_both_ways_in_finger_steps():
    grasps = two_grasps()
    offsets = range_scale_offsets(grasps.poses, CAMERA, 0.03, GRIPPER.finger_thickness)
    ray = grasps.poses[0, :3, 3] - CAMERA                                      # (0.52, 0, -0.27)
    np.testing.assert_allclose(offsets[0], 0.0)                                # the pose itself (g = 1)
    np.testing.assert_allclose(np.abs(offsets[:, 0]).max(axis=0), 0.03 * np.abs(ray), rtol=1e-9)
    # 3 % of 0.586 m is 1.76 cm: two steps of at most a finger's 1 cm each way, and g = 1.
    assert len(offsets) == 1 + 2 * 2
    np.testing.assert_allclose(offsets[2, 0], 0.03 * ray, rtol=1e-9)           # the scene 3 % farther
    np.testing.assert_allclose(offsets[4, 0], -0.03 * ray, rtol=1e-9)          # ... and 3 % nearer
    along_ray = np.sort(offsets[:, 0] @ ray / np.linalg.norm(ray))
    assert np.all(np.diff(along_ray) <= GRIPPER.finger_thickness + 1e-12)


def test_grasp_whose_fingers_would_slide_off_is_not_tolerant_one_across_it_is():
    points = thin_box()
    collider = SceneCollider(points, TABLE)
    objects = [ObjectCloud(1, "box", points, None, np.full(len(points), -1))]
    grasps = two_grasps()
    cfg = CandidatesConfig()
    # Without a range error both are good grasps: a free approach, the box between the fingers.
    exact, _ = depth_tolerant(grasps, objects, collider, CAMERA, GRIPPER, cfg, 0.0)
    np.testing.assert_array_equal(exact, [True, True])
    # At 3 %: moved 1.6 cm along its 2 cm finger height, the first leaves the 1 cm box outside
    # its closing region; the second only moves the box along its 8 cm opening.
    tolerant, _ = depth_tolerant(grasps, objects, collider, CAMERA, GRIPPER, cfg, 0.03)
    np.testing.assert_array_equal(tolerant, [False, True])
    # Only a target's top_k best-scored grasps are checked; off (0) or no viewpoint: none.
    top1, _ = tolerant_among_best(grasps, objects, collider, CAMERA, GRIPPER, dataclasses.replace(cfg, depth_tolerance_top_k=1))
    np.testing.assert_array_equal(top1, [False, False])
    np.testing.assert_array_equal(tolerant_among_best(grasps, objects, collider, CAMERA, GRIPPER, cfg)[0], [False, True])
    assert not tolerant_among_best(grasps, objects, collider, None, GRIPPER, cfg)[0].any()
    assert not tolerant_among_best(grasps, objects, collider, CAMERA, GRIPPER, cfg, 0.0)[0].any()
    assert tolerant_among_best(GraspSet.empty(), objects, collider, CAMERA, GRIPPER, cfg)[0].shape == (0,)


def test_a_hand_pushed_onto_the_object_is_backed_off_until_a_nearer_scene_spares_its_palm():
    """A top-down hand over an 8 cm tall box with its palm 5 mm above the top (the hand search's
    push to contact leaves it near): a scene 3 % nearer along the 0.57 m line of sight comes 7 mm
    up the approach, into the palm. Backed off by half that shift (3.6 mm) the palm clears the top
    at every scale and the closing region still holds the box: that back-off is the grasp given."""
    xs, ys, zs = np.arange(-0.005, 0.0051, 0.002), np.arange(-0.015, 0.0151, 0.002), np.arange(0.0, 0.0801, 0.002)
    points = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1).reshape(-1, 3)
    collider = SceneCollider(points, TABLE)
    objects = [ObjectCloud(1, "box", points, None, np.full(len(points), -1))]
    palm_bottom = GRIPPER.finger_depth / 2                      # above the grasp centre, along -approach
    poses = two_grasps()[1:].poses.copy()
    poses[0, 2, 3] = 0.08 + collider.point_radius + 0.005 - palm_bottom
    grasps = GraspSet(poses, [0.01], [0.9], [1])
    cfg = CandidatesConfig()
    assert collider.approach_free(grasps.poses, GRIPPER, cfg.approach_distance)[0]   # free as seen
    along = 0.03 * abs((grasps.poses[0, :3, 3] - CAMERA) @ grasps.poses[0, :3, 2])
    tolerant, backoff = depth_tolerant(grasps, objects, collider, CAMERA, GRIPPER, cfg, 0.03)
    assert tolerant[0]
    np.testing.assert_allclose(backoff[0], along / 2, rtol=1e-9)
    assert along > 0.005 > along / 2                           # the pose itself would not have done
    # The selector gives the backed-off pose.
    from mrgpd.screening import GraspSelector
    from mrgpd.config import ScreeningConfig
    best, flags = GraspSelector(ScreeningConfig(), cfg, GRIPPER).select(grasps, objects, collider, CAMERA, 0.03,
                                                                        wide_fraction=0.0)
    assert flags[0]
    np.testing.assert_allclose(best.poses[0, :3, 3], grasps.poses[0, :3, 3] - backoff[0] * grasps.poses[0, :3, 2])


def test_grasp_that_a_shift_pushes_into_a_neighbour_is_not_tolerant():
    box = thin_box()
    # A neighbour 2.8 cm beyond the box along +x: the open fingers (closing along x, at +-4.5 cm)
    # clear it as seen, but not with the scene 1.6 cm nearer along x.
    neighbour = thin_box() + [0.058, 0.0, 0.0]
    points = np.concatenate([box, neighbour])
    collider = SceneCollider(points, TABLE)
    objects = [ObjectCloud(1, "box", box, None, np.full(len(box), -1))]
    grasps = two_grasps()[1:]
    cfg = CandidatesConfig()
    assert depth_tolerant(grasps, objects, collider, CAMERA, GRIPPER, cfg, 0.0)[0][0]
    assert not depth_tolerant(grasps, objects, collider, CAMERA, GRIPPER, cfg, 0.03)[0][0]


def test_checking_in_rank_blocks_chooses_what_checking_all_would():
    """Many grasps over the box at random yaws and offsets, two targets: the blockwise check
    marks, per target, the same best tolerant grasp as the check of all top_k."""
    from mrgpd.screening import select_best_per_target

    rng = np.random.default_rng(0)
    box = thin_box()
    other = thin_box() + [0.0, 0.12, 0.0]
    points = np.concatenate([box, other])
    collider = SceneCollider(points, TABLE)
    objects = [ObjectCloud(1, "a", box, None, np.full(len(box), -1)), ObjectCloud(2, "b", other, None, np.full(len(other), -1))]
    poses, ids = [], []
    for k in range(80):
        yaw = rng.uniform(0, np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R_CLOSE_ALONG_Y
        iid = 1 + k % 2
        centre = np.array([0.0, 0.12 * (iid - 1), 0.03]) + rng.uniform(-0.004, 0.004, 3) * [1, 1, 0]
        poses.append(make_transform(R, centre))
        ids.append(iid)
    grasps = GraspSet(np.stack(poses), np.full(80, 0.03), rng.uniform(0, 1, 80), ids)
    cfg = CandidatesConfig(depth_tolerance=0.03, depth_tolerance_top_k=40)
    blockwise, _ = tolerant_among_best(grasps, objects, collider, CAMERA, GRIPPER, cfg)
    full, _ = depth_tolerant(grasps, objects, collider, CAMERA, GRIPPER, cfg, 0.03)
    assert full.any() and (~full).any() and not (blockwise & ~full).any()
    a, fa = select_best_per_target(grasps, prefer=blockwise)
    b, fb = select_best_per_target(grasps, prefer=full)
    np.testing.assert_array_equal(a.poses, b.poses)
    np.testing.assert_array_equal(fa, fb)


def test_a_wall_between_the_checked_ends_is_found_by_the_finger_thickness_steps():
    """At 4 % the scene moves up to 2.08 cm along x (0.04 x 0.52 m, the camera level with the
    grasp: all across the approach), checked
    in ceil(2.08 / 1.0) = 3 steps: 0.69, 1.39, 2.08 cm each way. The open +x finger spans
    x in [4, 5] cm (4 cm half opening, 1 cm thick) and each point is a 1.5 mm ball. A 4 mm wall
    at x in [5.3, 5.7] cm is clear of the finger unmoved (5.15) and at the far end (moved to
    [6.08, 7.08] - 0.15), but the step at 0.69 cm (finger [4.69, 5.69] + 0.15) sweeps into it:
    two end checks would pass the grasp, the steps fail it."""
    box = thin_box()
    cfg = dataclasses.replace(CandidatesConfig(), depth_tolerance=0.04)
    grasps = two_grasps()[1:]                       # closing along x, across the 1 cm side
    shift = range_scale_offsets(grasps.poses, CAMERA_LEVEL, 0.04, GRIPPER.finger_thickness).max(axis=0)[0]
    np.testing.assert_allclose(shift, [0.04 * 0.6 * np.sin(np.radians(60)), 0.0, 0.0], atol=1e-12)
    objects = [ObjectCloud(1, "box", box, None, np.full(len(box), -1))]
    ys, zs = np.arange(-0.015, 0.0151, 0.002), np.arange(0.0, 0.0401, 0.002)
    for wall_x, tolerant in ((np.arange(0.053, 0.0571, 0.001), False), (np.arange(0.075, 0.0791, 0.001), True)):
        wall = np.stack(np.meshgrid(wall_x, ys, zs, indexing="ij"), -1).reshape(-1, 3)
        collider = SceneCollider(np.concatenate([box, wall]), TABLE)
        ends = grasps.poses.copy().repeat(3, axis=0)
        ends[1, :3, 3] += shift
        ends[2, :3, 3] -= shift
        # Unmoved and at both ends of the shift the hand comes in freely...
        assert collider.approach_free(ends, GRIPPER, cfg.approach_distance).all()
        # ...so only the steps between can tell the near wall from the far one.
        assert depth_tolerant(grasps, objects, collider, CAMERA_LEVEL, GRIPPER, cfg, 0.04)[0][0] == tolerant


def test_the_table_fallback_backs_a_hand_off_only_while_it_still_holds_its_target():
    """The top-down hand over the 4 cm box with its fingertips 2 mm above the table: a scene 3 %
    nearer brings the table about 8 mm up the approach, so only the full back-off clears it, and
    that is given while the closing region still holds the box; a target it would leave is not."""
    from mrgpd.candidates.depth_tolerance import clear_of_table

    points = thin_box()
    objects = [ObjectCloud(1, "box", points, None, np.full(len(points), -1))]
    poses = two_grasps()[1:].poses.copy()
    poses[0, 2, 3] = GRIPPER.finger_depth / 2 + 0.002
    grasps = GraspSet(poses, [0.01], [0.9], [1])
    along = 0.03 * abs((poses[0, :3, 3] - CAMERA) @ poses[0, :3, 2])
    cfg = CandidatesConfig()
    clear, backoff = clear_of_table(grasps, objects, TABLE, CAMERA, GRIPPER, cfg, 0.03)
    assert clear[0] and backoff[0] == pytest.approx(along, rel=1e-9) and along > 0.006
    greedy = dataclasses.replace(cfg, min_points_closing=len(points) + 1)    # no back-off holds that many
    clear, backoff = clear_of_table(grasps, objects, TABLE, CAMERA, GRIPPER, greedy, 0.03)
    assert not clear[0] and backoff[0] == 0.0
    assert clear_of_table(grasps, objects, None, CAMERA, GRIPPER, cfg, 0.03)[0].all()   # no table: nothing to clear


def test_a_grasp_tolerant_at_the_wide_factor_comes_before_a_better_scored_one_tolerant_at_d():
    """The thin box's two grasps at d = 1.5 %: both tolerant, so the better-scored one (closing
    across the 3 cm side) is chosen. With a wide fraction of 3 % checked first, which only the
    other passes, it is chosen, still flagged tolerant."""
    from mrgpd.config import ScreeningConfig
    from mrgpd.screening import GraspSelector
    points = thin_box()
    collider = SceneCollider(points, TABLE)
    objects = [ObjectCloud(1, "box", points, None, np.full(len(points), -1))]
    grasps = two_grasps()
    cfg = CandidatesConfig()
    np.testing.assert_array_equal(depth_tolerant(grasps, objects, collider, CAMERA, GRIPPER, cfg, 0.015)[0],
                                  [True, True])
    selector = GraspSelector(ScreeningConfig(), cfg, GRIPPER)
    plain, flags = selector.select(grasps, objects, collider, CAMERA, 0.015, wide_fraction=0.0)
    assert plain.scores.tolist() == [0.9] and flags.tolist() == [True]
    wide, flags = selector.select(grasps, objects, collider, CAMERA, 0.015, wide_fraction=0.03)
    assert wide.scores.tolist() == [0.8] and flags.tolist() == [True]
    # The default wide fraction, candidates.depth_tolerance_wide (6 %), it passes too.
    assert selector.select(grasps, objects, collider, CAMERA, 0.015)[0].scores.tolist() == [0.8]


def test_a_hand_that_a_farther_scene_leaves_on_the_top_face_lacks_the_far_contacts_grade():
    """An 8 cm tall box seen from straight above, 1 cm (x) by 3 cm (y), its top and its two y
    faces observed with their normals. Two top-down grasps closing across y: one with its
    fingertips 1.65 cm below the top, one 3 cm. With the scene 3 % farther (the hand 1.56 cm up
    the line of sight) the first one's fingertips are 0.9 mm below the top and its closing region
    holds the top face alone, no point facing a pad: tolerant on its point count (grade 1), not
    with the far-scene half-grasp test (grade 2). The deeper one still meets both faces there
    and has grade 2."""
    xs, ys, zs = np.arange(-0.005, 0.0051, 0.002), np.arange(-0.015, 0.0151, 0.002), np.arange(0.0, 0.0781, 0.002)
    top = np.stack(np.meshgrid(xs, ys, [0.08], indexing="ij"), -1).reshape(-1, 3)
    sides = [np.stack(np.meshgrid(xs, [y], zs, indexing="ij"), -1).reshape(-1, 3) for y in (-0.015, 0.015)]
    points = np.concatenate([top] + sides)
    normals = np.concatenate([np.tile([0.0, 0.0, 1.0], (len(top), 1)), np.tile([0.0, -1.0, 0.0], (len(sides[0]), 1)),
                              np.tile([0.0, 1.0, 0.0], (len(sides[1]), 1))])
    camera_above = np.array([0.0, 0.0, 0.6])
    collider = SceneCollider(points, TABLE)
    objects = [ObjectCloud(1, "box", points, normals, np.full(len(points), -1))]
    half_depth = GRIPPER.closing_region_half_extents()[2]                  # the closing region's reach from the centre
    poses = np.stack([make_transform(R_CLOSE_ALONG_Y, [0.0, 0.0, 0.08 - tip + half_depth]) for tip in (0.0165, 0.03)])
    grasps = GraspSet(poses, [0.03, 0.03], [0.9, 0.8], [1, 1])
    cfg = CandidatesConfig()
    counted, _ = depth_tolerant(grasps, objects, collider, camera_above, GRIPPER, cfg, 0.03)
    np.testing.assert_array_equal(counted, [True, True])
    graded, backoff = depth_tolerant(grasps, objects, collider, camera_above, GRIPPER, cfg, 0.03, far_contacts=True)
    np.testing.assert_array_equal(graded, [1, 2])      # 2: the far-scene half grasp too
    np.testing.assert_array_equal(backoff, [0.0, 0.0])
    np.testing.assert_array_equal(tolerant_among_best(grasps, objects, collider, camera_above, GRIPPER, cfg, 0.03,
                                                      far_contacts=True)[0], [1, 2])
    # Through the selector: the better-scored shallow grasp is no longer the one preferred; it
    # stays tolerant, ranked below the other.
    from mrgpd.screening import GraspSelector
    from mrgpd.config import ScreeningConfig
    best, flags = GraspSelector(ScreeningConfig(), cfg, GRIPPER).select(grasps, objects, collider, camera_above, 0.03,
                                                                        wide_fraction=0.0, far_contacts=True)
    assert flags[0] and best.scores[0] == 0.8
    best, _ = GraspSelector(ScreeningConfig(), cfg, GRIPPER).select(grasps, objects, collider, camera_above, 0.03,
                                                                    wide_fraction=0.0)
    assert best.scores[0] == 0.9
