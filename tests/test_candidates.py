"""Grasp candidates (mrgpd.candidates): known geometry in, known grasps out.

World frame: table top z = 0, camera up and to the side. Synthetic clouds are
sampled at 3 mm with analytic outward normals, as a voxel-filtered view would be.
"""
from __future__ import annotations

import numpy as np
import pytest

from mrgpd.candidates import SceneCollider, antipodal_test, generate_candidates
from mrgpd.config import CandidatesConfig, PerceptionConfig
from mrgpd.errors import InputError
from mrgpd.geometry import make_transform
from mrgpd.gripper import GripperGeometry
from mrgpd.types import ObjectCloud

VIEWPOINT = np.array([0.0, -0.45, 0.45])
STEP = 0.003
BOX = np.array([0.05, 0.12, 0.06])  # 5 cm across x fits the hand, 12 cm along y does not
TABLE = PerceptionConfig()          # the table (support plane) settings


@pytest.fixture(scope="module")
def gripper():
    return GripperGeometry.load("panda")


def _grid(a, b, step=STEP):
    u, v = np.meshgrid(np.arange(-a, a + 1e-9, step), np.arange(-b, b + 1e-9, step), indexing="ij")
    return u.ravel(), v.ravel()


def box_surface(size=BOX):
    """All five exposed faces (no bottom) of a box standing on the table at the origin."""
    h = size / 2
    pts, nrm = [], []
    for axis in range(3):
        o1, o2 = [i for i in range(3) if i != axis]
        for sign in (-1.0, 1.0):
            if axis == 2 and sign < 0:
                continue  # the bottom rests on the table
            u, v = _grid(h[o1], h[o2])
            p = np.zeros((len(u), 3))
            p[:, o1], p[:, o2], p[:, axis] = u, v, sign * h[axis]
            n = np.zeros_like(p)
            n[:, axis] = sign
            pts.append(p)
            nrm.append(n)
    p, n = np.concatenate(pts), np.concatenate(nrm)
    p[:, 2] += h[2]
    return p, n


def cylinder_surface(radius=0.025, height=0.10):
    th = np.arange(0, 2 * np.pi, STEP / radius)
    z = np.arange(0, height + 1e-9, STEP)
    tt, zz = np.meshgrid(th, z, indexing="ij")
    side = np.stack([radius * np.cos(tt.ravel()), radius * np.sin(tt.ravel()), zz.ravel()], 1)
    n_side = np.stack([np.cos(tt.ravel()), np.sin(tt.ravel()), np.zeros(tt.size)], 1)
    u, v = _grid(radius, radius)
    cap = np.stack([u, v, np.full(len(u), height)], 1)[u ** 2 + v ** 2 <= radius ** 2]
    return np.concatenate([side, cap]), np.concatenate([n_side, np.tile([0, 0, 1.0], (len(cap), 1))])


def table(extent=0.2):
    u, v = _grid(extent, extent, 0.004)
    return np.stack([u, v, np.zeros(len(u))], 1)


def seen(points, normals):
    """The part a camera at VIEWPOINT sees: faces turned towards it."""
    keep = np.einsum("ij,ij->i", normals, VIEWPOINT - points) > 0
    return points[keep], normals[keep]


def candidates_on(points, normals, gripper, seed=0, **overrides):
    cfg = CandidatesConfig(num_samples=120, **overrides)
    obj = ObjectCloud(1, "thing", points, normals, np.full(len(points), -1), 1.0, "world")
    scene = np.concatenate([points, table()])
    return generate_candidates(obj, scene, gripper, cfg, TABLE, np.random.default_rng(seed), viewpoint=VIEWPOINT)


def test_box_gets_antipodal_grasps_across_opposite_faces(gripper):
    p_true, n_true = box_surface()
    g = candidates_on(*seen(p_true, n_true), gripper)
    assert len(g) >= 20
    assert g.frame == "world" and np.all(g.instance_ids == 1)
    R = g.poses[:, :3, :3]
    assert np.allclose(R.transpose(0, 2, 1) @ R, np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(R), 1.0)
    assert np.all((g.widths >= gripper.min_width) & (g.widths <= gripper.max_width))
    res = antipodal_test(g.poses, p_true, n_true, gripper)
    good = g[res.antipodal]
    assert len(good) >= 0.3 * len(g)
    # Antipodal grasps close across the two x faces, 5 cm apart: never across the 12 cm side.
    closing = good.closing_directions
    assert np.all(np.abs(closing[:, 0]) > np.cos(np.deg2rad(20)))
    assert np.allclose(good.widths, BOX[0], atol=0.006)
    # Every candidate is above the table.
    assert np.all(g.positions[:, 2] > 0)


def test_grasp_across_an_edge_is_not_antipodal(gripper):
    p_true, n_true = box_surface()
    # Top-down, closing at 45 degrees to the faces, centred on the vertical edge at (+x, +y) corner:
    # the pads meet the two side faces with normals 45 degrees off the closing line.
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    y = np.array([c, -s, 0.0])
    z = np.array([0.0, 0.0, -1.0])
    R = np.stack([np.cross(y, z), y, z], axis=1)
    corner = np.array([BOX[0] / 2, BOX[1] / 2, 0.0])
    edge = make_transform(R, corner + np.array([0, 0, BOX[2] - 0.02]))
    across = make_transform(np.stack([np.cross([1.0, 0, 0], z), [1.0, 0, 0], z], axis=1),
                            np.array([0.0, 0.0, BOX[2] - 0.02]))
    res = antipodal_test(np.stack([edge, across]), p_true, n_true, gripper)
    assert not res.antipodal[0]
    assert res.antipodal[1]


def test_cylinder_gets_grasps_across_its_diameter(gripper):
    radius = 0.025
    p_true, n_true = cylinder_surface(radius)
    g = candidates_on(*seen(p_true, n_true), gripper)
    res = antipodal_test(g.poses, p_true, n_true, gripper)
    good = g[res.antipodal]
    assert len(good) >= 10
    y = good.closing_directions
    # Closing line horizontal-ish and through the axis, width = diameter.
    normal_to_axis = np.cross(y, [0, 0, 1.0])
    normal_to_axis /= np.linalg.norm(normal_to_axis, axis=1, keepdims=True)
    miss = np.abs(np.einsum("ij,ij->i", good.positions * [1, 1, 0], normal_to_axis))
    # Hands rotate about the line through the sample, so some close on a chord: the friction
    # cone bounds the offset of the contacts by R sin(20 deg), the pads reach hand_height / 2 more.
    assert np.all(np.abs(y[:, 2]) < np.sin(np.deg2rad(20)))
    assert np.all(miss < radius * np.sin(np.deg2rad(20)) + gripper.hand_height / 2)
    assert np.median(miss) < 0.006 and np.count_nonzero(miss < 0.002) >= 5
    assert np.median(np.abs(good.widths - 2 * radius)) < 0.005


def test_candidate_through_the_table_is_removed(gripper):
    z = np.array([0.0, 0.0, -1.0])
    R = np.stack([np.cross([1.0, 0, 0], z), [1.0, 0, 0], z], axis=1)
    half_depth = gripper.finger_depth / 2
    through = make_transform(R, [0.0, 0.0, half_depth - 0.01])  # fingertips 1 cm into the table
    above = make_transform(R, [0.0, 0.0, half_depth + 0.01])
    plane = np.array([0.0, 0.0, 1.0, 0.0])
    # Table as a plane (half-space test), and as points only (FCL's narrow phase decides).
    with_plane = SceneCollider(table(), plane).collision_free(np.stack([through, above]), gripper)
    assert with_plane.tolist() == [False, True]
    points_only = SceneCollider(table(), None, point_radius=0.0015).collision_free(np.stack([through, above]), gripper)
    assert points_only.tolist() == [False, True]
    # A ball 1 mm off a fingertip: no centre inside a box, so only FCL can call it a collision.
    tip = above[:3, 3] + R @ np.array([0.0, gripper.max_width / 2 + gripper.finger_thickness / 2,
                                        half_depth + 0.001])
    grazing = SceneCollider(tip[None], None, point_radius=0.0015).collision_free(above[None], gripper)
    clear = SceneCollider(tip[None], None, point_radius=0.0005).collision_free(above[None], gripper)
    assert grazing.tolist() == [False] and clear.tolist() == [True]


def test_candidates_never_cross_the_table_or_a_neighbour(gripper):
    p_true, n_true = box_surface()
    p, n = seen(p_true, n_true)
    neighbour, _ = box_surface(np.array([0.03, 0.03, 0.08]))
    neighbour += [0.065, 0.0, 0.0]  # 4 cm gap beside the +x face
    cfg = CandidatesConfig(num_samples=120)
    obj = ObjectCloud(1, "thing", p, n, np.full(len(p), -1), 1.0, "world")
    scene = np.concatenate([p, neighbour, table()])
    g = generate_candidates(obj, scene, gripper, cfg, TABLE, np.random.default_rng(0), viewpoint=VIEWPOINT)
    assert len(g) > 0
    # No observed point (the neighbour included) inside a finger or the palm, nothing below z = 0.
    collider = SceneCollider(np.concatenate([p, neighbour]), np.array([0, 0, 1.0, 0]), point_radius=0.0)
    assert np.all(collider.collision_free(g.poses, gripper))
    # Without the neighbour in the scene, some hands would have gone through it.
    alone = generate_candidates(obj, np.concatenate([p, table()]), gripper, cfg, TABLE, np.random.default_rng(0),
                                viewpoint=VIEWPOINT)
    assert not np.all(collider.collision_free(alone.poses, gripper))


def test_same_seed_same_candidates(gripper):
    p, n = seen(*box_surface())
    a = candidates_on(p, n, gripper, seed=3)
    b = candidates_on(p, n, gripper, seed=3)
    c = candidates_on(p, n, gripper, seed=4)
    assert np.array_equal(a.poses, b.poses) and np.array_equal(a.widths, b.widths)
    assert len(a) != len(c) or not np.array_equal(a.poses, c.poses)


def test_bad_and_tiny_clouds(gripper):
    cfg = CandidatesConfig(num_samples=50)
    rng = np.random.default_rng(0)

    def cloud(points, normals):
        return ObjectCloud(1, "x", points, normals, np.full(len(points), -1), 1.0, "world")

    empty = generate_candidates(cloud(np.zeros((0, 3)), np.zeros((0, 3))), None, gripper, cfg, TABLE, rng)
    assert len(empty) == 0 and empty.frame == "world"
    tiny = np.array([[0.0, 0, 0.05], [0.001, 0, 0.05]])
    assert len(generate_candidates(cloud(tiny, np.tile([0, 0, 1.0], (2, 1))), None, gripper, cfg, TABLE, rng)) == 0
    with pytest.raises(InputError, match="normals"):
        generate_candidates(cloud(tiny, None), None, gripper, cfg, TABLE, rng)
    nan = tiny.copy()
    nan[0, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        generate_candidates(cloud(nan, np.tile([0, 0, 1.0], (2, 1))), None, gripper, cfg, TABLE, rng)
    with pytest.raises(InputError, match="scene_points"):
        generate_candidates(cloud(tiny, np.tile([0, 0, 1.0], (2, 1))), np.full((3, 3), np.nan), gripper, cfg, TABLE,
                            rng)
    # No hand at all on an empty batch of poses.
    assert SceneCollider(tiny).collision_free(np.zeros((0, 4, 4)), gripper).shape == (0,)
    assert antipodal_test(np.zeros((0, 4, 4)), tiny, np.tile([0, 0, 1.0], (2, 1)), gripper).antipodal.shape == (0,)


def test_top_down_approaches_are_admitted_beside_the_view_cone():
    from mrgpd.candidates.hand_search import hand_frames, hypothesis_rotations
    from mrgpd.candidates.local_frame import LocalFrames

    # A box face turned to the camera; rotating about its horizontal axis sweeps the approach
    # from horizontal (t = 0) to straight down (t = -90 deg). The line of sight is ~43 deg
    # below horizontal, so a 30 deg view cone alone never reaches straight down.
    one = lambda v: np.array([v], dtype=np.float64)  # noqa: E731
    frames = LocalFrames(one([0, 0, 0.03]), one([0, -1.0, 0]), one([0, 0, -1.0]), one([1.0, 0, 0]),
                         np.array([True]), np.array([0]), np.array([False]))
    table_plane = np.array([0, 0, 1.0, 0])
    down = np.array([0, 0, -1.0])

    def approach_angles_to_down(topdown):
        hf = hand_frames(frames, 8, VIEWPOINT, 30.0, table_plane, topdown)
        Z = hypothesis_rotations(hf)[..., 2][hf.angle_ok]
        return np.degrees(np.arccos(np.clip(Z @ down, -1, 1)))

    assert approach_angles_to_down(0.0).min() > 15.0
    with_top = approach_angles_to_down(10.0)
    assert with_top.min() <= 10.0 and len(with_top) == 8
    # every angle lies in one of the two cones
    hf = hand_frames(frames, 8, VIEWPOINT, 30.0, table_plane, 10.0)
    Z = hypothesis_rotations(hf)[..., 2][hf.angle_ok]
    sight = (frames.origins[0] - VIEWPOINT) / np.linalg.norm(frames.origins[0] - VIEWPOINT)
    to_sight = np.degrees(np.arccos(np.clip(Z @ sight, -1, 1)))
    assert np.all((to_sight <= 30.0 + 1e-6) | (with_top <= 10.0 + 1e-6))


def test_closing_points_reach_min_grasp_depth_into_the_hand(gripper):
    p, n = seen(*box_surface())
    shallow = candidates_on(p, n, gripper, min_grasp_depth=0.0, min_grasp_depth_at_table=0.0)
    deep = candidates_on(p, n, gripper, min_grasp_depth=0.03, min_grasp_depth_at_table=0.03)
    assert 0 < len(deep) < len(shallow)
    tips = gripper.finger_depth / 2  # fingertips at +finger_depth/2 along the approach (z)
    for T, w in zip(deep.poses, deep.widths):
        local = (p - T[:3, 3]) @ T[:3, :3]
        inside = ((np.abs(local[:, 0]) <= gripper.hand_height / 2) & (np.abs(local[:, 1]) <= w / 2 + 1e-3)
                  & (np.abs(local[:, 2]) <= tips))
        assert inside.any() and tips - local[inside, 2].min() >= 0.03 - 0.004  # one push step of slack


def test_approach_path_must_be_free(gripper):
    # A top-down hand whose grasp pose is free, with a ball 3 cm above the palm: the hand
    # coming down from 5 cm back sweeps through it, from 2 cm back it does not.
    z = np.array([0.0, 0.0, -1.0])
    R = np.stack([np.cross([1.0, 0, 0], z), [1.0, 0, 0], z], axis=1)
    pose = make_transform(R, [0.0, 0.0, 0.10])
    palm_top = 0.10 + gripper.finger_depth / 2 + gripper.palm_depth
    ball = np.array([[0.0, 0.0, palm_top + 0.03]])
    collider = SceneCollider(ball, None, point_radius=0.0015)
    assert collider.collision_free(pose[None], gripper).tolist() == [True]
    assert collider.approach_free(pose[None], gripper, 0.05).tolist() == [False]
    assert collider.approach_free(pose[None], gripper, 0.02).tolist() == [True]


def test_the_executor_starts_the_hand_where_the_planner_checked_the_approach():
    """One key, candidates.approach_distance: the corridor the candidate search checks free is the
    one the simulated hand comes in along (it appears that far back along the approach)."""
    from types import SimpleNamespace

    from mrgpd.config import Config, with_values
    from mrgpd.sim.execution import execute_grasp

    class Spawned(Exception):
        pass

    def spawn(T_pre, opening):
        raise Spawned(T_pre)

    grasp = make_transform(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.05])  # approach straight down
    for distance in (0.05, 0.08):
        cfg = with_values(Config(), {"candidates.approach_distance": distance})
        world = SimpleNamespace(cfg=cfg, gripper=GripperGeometry.load("panda"),
                                hand=SimpleNamespace(spawn=spawn, remove=lambda: None))
        with pytest.raises(Spawned) as spawned:
            execute_grasp(world, grasp, 0.05)
        np.testing.assert_allclose(spawned.value.args[0][:3, 3], [0.0, 0.0, 0.05 + distance])


def test_pregrasp_table_clearance_keeps_the_open_hand_above_the_table(gripper):
    # A table seen through depth noise may be higher than it looks: with a clearance, every
    # candidate's open hand at the pre-grasp (approach_distance back) clears the plane by it.
    from mrgpd.candidates.collision import boxes_below_plane

    p, n = seen(*box_surface())
    plane = np.array([0.0, 0.0, 1.0, 0.0])
    loose = candidates_on(p, n, gripper)
    clear = candidates_on(p, n, gripper, pregrasp_table_clearance=0.02)

    def pregrasp(g):
        T = g.poses.copy()
        T[:, :3, 3] -= CandidatesConfig().approach_distance * T[:, :3, 2]
        return T

    assert len(clear) > 0 and not np.any(boxes_below_plane(pregrasp(clear), gripper, plane, 0.02))
    assert np.any(boxes_below_plane(pregrasp(loose), gripper, plane, 0.02))  # it did remove some


def test_flat_bar_is_grasped_over_its_whole_height(gripper):
    # A bar lying down, 1.5 cm tall: no hand can take 2 cm of it, but one whose fingertips
    # are down at the table holds its whole height across the 3.4 cm side.
    bar = np.array([0.034, 0.14, 0.015])
    p, n = seen(*box_surface(bar))
    g = candidates_on(p, n, gripper)
    assert len(g) > 0
    widths_ok = np.abs(g.widths - bar[0]) < 0.006
    assert np.mean(widths_ok) > 0.5
    tips_z = (g.poses[:, :3, 3] + g.poses[:, :3, 2] * gripper.finger_depth / 2)[:, 2]
    assert np.median(tips_z) < 0.008  # down at the table
    assert len(candidates_on(p, n, gripper, min_grasp_depth_at_table=0.02)) == 0


def test_the_three_neighbour_pair_queries_give_the_same_pairs():
    """A 1 cm grid and three centres, radius 1.5 cm: a centre on the grid has the grid points at
    0, 1 and sqrt(2) cm within reach (1 + 6 + 12 = 19), one far off none. ball_pairs sorts by
    owner, the grouped query keeps owners ascending, the unordered one the same set."""
    from scipy.spatial import cKDTree

    from mrgpd.candidates.local_frame import ball_pairs, ball_pairs_grouped, ball_pairs_unordered

    g = np.arange(-3, 4) * 0.01
    points = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    centres = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.5, 0.5, 0.5]])  # the last one: no neighbour
    tree = cKDTree(points)
    # Offsets (i, j, k) cm with i^2 + j^2 + k^2 <= 2.25: 1 + 6 (one axis) + 12 (two axes) = 19.
    expected = sum(1 for i in range(-1, 2) for j in range(-1, 2) for k in range(-1, 2) if i * i + j * j + k * k <= 2)
    assert expected == 19
    owner, index = ball_pairs(tree, centres, 0.015)
    assert np.array_equal(np.bincount(owner, minlength=3), [19, 19, 0]) and np.all(np.diff(owner) >= 0)
    pairs = set(zip(owner.tolist(), index.tolist()))
    o_g, i_g = ball_pairs_grouped(tree, centres, 0.015)
    assert np.all(np.diff(o_g) >= 0) and set(zip(o_g.tolist(), i_g.tolist())) == pairs and len(o_g) == len(owner)
    o_u, i_u = ball_pairs_unordered(tree, centres, 0.015)
    assert set(zip(o_u.tolist(), i_u.tolist())) == pairs and len(o_u) == len(owner)
    for fn in (ball_pairs, ball_pairs_grouped, ball_pairs_unordered):
        o, i = fn(tree, np.zeros((0, 3)), 0.015)
        assert len(o) == len(i) == 0
