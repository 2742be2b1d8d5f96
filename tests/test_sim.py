"""The PyBullet world: scenes, camera, grasp execution, recording."""
from __future__ import annotations

import json

import numpy as np
import pytest

from mrgpd.config import Config, with_values
from mrgpd.geometry import deproject, make_transform, transform_points
from mrgpd.sim import World, top_down_grasp
from mrgpd.sim.objects import load_object_set, resolve_mesh


def _cfg(noise: str = "none") -> Config:
    return with_values(Config(), {"camera.noise": noise})


def _lone(world: World, label: str, split: str = "train"):
    spec = next(s for s in world.object_set.instances(split) if s.label == label)
    z = -world._lowest_z(spec, np.eye(3)) + 0.001
    iid = world.add_object(spec, make_transform(np.eye(3), [0.0, 0.0, z]))
    world.settle()
    return iid


@pytest.fixture
def world():
    w = World(_cfg(), seed=0)
    yield w
    w.close()


def test_object_sets_cover_classes_and_splits():
    objects = load_object_set()
    assert len(objects.classes) >= 8
    for label in objects.classes:
        train = [s for s in objects.instances("train") if s.label == label]
        test = [s for s in objects.instances("test") if s.label == label]
        assert len(train) >= 2 and len(test) >= 1
        assert not {s.name for s in train} & {s.name for s in test}
    unseen = objects.instances("unseen")
    assert len(unseen) == 500 and {s.label for s in unseen} == {"object"}
    assert all(500 <= int(s.name[-3:]) <= 999 for s in unseen)
    for s in objects.instances("train")[:3]:
        assert resolve_mesh(s.mesh_ref) == s.visual and s.visual.exists()


@pytest.mark.parametrize("scene_type", ["pile", "packed"])
def test_same_seed_same_scene(scene_type):
    poses = []
    for _ in range(2):
        with World(_cfg(), seed=7) as w:
            objs = w.reset_scene(scene_type, 4, "train")
            poses.append(([o.label for o in objs], np.array([o.T_world_object for o in objs])))
    assert poses[0][0] == poses[1][0] and len(poses[0][0]) > 0
    np.testing.assert_allclose(poses[0][1], poses[1][1], atol=1e-9)
    with World(_cfg(), seed=8) as w:
        other = w.reset_scene(scene_type, 4, "train")
    assert [o.label for o in other] != poses[0][0] or not np.allclose(
        np.array([o.T_world_object for o in other])[:, :3, 3], poses[0][1][:, :3, 3])


def test_packed_objects_upright_in_workspace_and_instance_ids():
    with World(_cfg(), seed=3) as w:
        objs = w.reset_scene("packed", 5, "train")
        assert [o.instance_id for o in objs] == list(range(1, len(objs) + 1))
        for o in objs:
            assert np.all(np.abs(o.T_world_object[:2, 3]) <= 0.15)
            mesh = w.object_mesh(o.instance_id)
            assert mesh.bounds[0, 2] > -0.003  # resting on the table, not through it


def test_render_shapes_dtypes_and_instances():
    with World(_cfg("gamma"), seed=1) as w:
        objs = w.reset_scene("packed", 4, "train")
        frame = w.render()
        H, W = w.cfg.camera.height, w.cfg.camera.width
        assert frame.color.shape == (H, W, 3) and frame.color.dtype == np.uint8
        assert frame.depth_m.shape == (H, W) and frame.depth_m.dtype == np.float32
        assert frame.instances.shape == (H, W) and frame.instances.dtype == np.uint16
        ids = set(np.unique(frame.instances)) - {0}
        assert ids <= {o.instance_id for o in objs} and len(ids) >= len(objs) - 1  # one may be hidden
        assert [o.instance_id for o in frame.objects] == [o.instance_id for o in objs]
        # the default view: about 60 deg from vertical at 0.6 m from the workspace centre
        eye = frame.T_world_camera[:3, 3]
        assert np.linalg.norm(eye) == pytest.approx(0.6, abs=1e-6)
        assert np.degrees(np.arccos(eye[2] / np.linalg.norm(eye))) == pytest.approx(60.0, abs=1e-6)
        assert np.all(frame.depth_m[frame.instances > 0] > 0.3)


def test_depth_lies_on_the_ground_truth_mesh(world):
    """Deprojected depth of an object's pixels lands on its mesh (camera model and poses agree)."""
    from scipy.spatial import cKDTree
    import trimesh

    iid = _lone(world, "box")
    frame = world.render(noise=False)
    points_camera, pix = deproject(frame.depth_m, frame.intrinsics)
    sel = frame.instances.reshape(-1)[pix] == iid
    assert sel.sum() > 500
    points_world = transform_points(frame.T_world_camera, points_camera[sel])
    surface, _ = trimesh.sample.sample_surface(world.object_mesh(iid), 20000, seed=0)
    dist, _ = cKDTree(surface).query(points_world)
    assert np.median(dist) < 0.002 and np.percentile(dist, 99) < 0.004


def test_top_down_grasp_on_lone_box_succeeds(world):
    iid = _lone(world, "box")
    T, width = top_down_grasp(world.object_mesh(iid), world.gripper)
    assert 0.02 < width < world.gripper.max_width
    outcome = world.execute_grasp(T, width)
    assert outcome.success and outcome.reason == "success" and outcome.instance_id == iid
    assert outcome.width > 0.1 * world.gripper.max_width
    assert [o.instance_id for o in world.objects()] == []  # the grasped object is removed


def test_grasp_at_empty_air_has_no_contact(world):
    _lone(world, "box")
    T = make_transform(np.diag([1.0, -1.0, -1.0]), [0.12, 0.12, 0.04])  # approach down, far from the box
    outcome = world.execute_grasp(T, 0.05)
    assert not outcome.success and outcome.reason == "no_contact"
    assert len(world.objects()) == 1


def test_grasp_through_the_table_is_a_collision(world):
    iid = _lone(world, "box")
    T, width = top_down_grasp(world.object_mesh(iid), world.gripper)
    T[2, 3] = -0.03  # fingers well below the table top
    outcome = world.execute_grasp(T, width)
    assert not outcome.success and outcome.reason in ("collision_pregrasp", "collision_approach")
    assert len(world.objects()) == 1


@pytest.mark.parametrize("rule, success, reason", [("stop", True, "success"), ("strict", False, "collision_approach")])
def test_too_deep_grasp_follows_the_approach_contact_rule(rule, success, reason):
    """A grasp planned 2 cm too deep (fingertips into the table): the benchmark's rule halts the
    hand at the contact and closes there; the strict rule calls it a blocked approach."""
    cfg = with_values(_cfg(), {"sim.approach_contact": rule})
    with World(cfg, seed=0) as w:
        iid = _lone(w, "box")
        T, width = top_down_grasp(w.object_mesh(iid), w.gripper)
        T[:3, 3] += 0.02 * T[:3, 2]
        outcome = w.execute_grasp(T, width)
    assert (outcome.success, outcome.reason) == (success, reason)
    if success:
        assert outcome.instance_id == iid


@pytest.mark.parametrize("name", ["approach_contact", "pregrasp_opening"])
def test_unknown_execution_rule_is_an_input_error(world, name):
    from mrgpd.errors import InputError

    world.cfg = with_values(world.cfg, {f"sim.{name}": "maybe"})
    with pytest.raises(InputError, match=f"sim.{name}"):
        world.execute_grasp(np.eye(4), 0.05)


def test_bad_grasp_pose_is_an_input_error(world):
    from mrgpd.errors import InputError

    with pytest.raises(InputError):
        world.execute_grasp(np.full((4, 4), np.nan), 0.05)


def test_record_writes_readable_scenes(tmp_path):
    from mrgpd.io import read_scene
    from mrgpd.sim.record import record_scenes

    paths = record_scenes(tmp_path / "ds", 2, "packed", 3, 5, "train", _cfg("gamma"), progress=False)
    assert len(paths) == 2
    for p in paths:
        frame = read_scene(p)
        assert frame.color.shape == (480, 640, 3) and frame.instances is not None
        objects = json.loads((p / "objects.json").read_text())
        assert {o["instance_id"] for o in objects} >= set(np.unique(frame.instances)) - {0}
        assert all(resolve_mesh(o["mesh"]).exists() for o in objects)
        assert json.loads((p / "sim.json").read_text())["scene_type"] == "packed"
    # same base seed, same scenes
    again = record_scenes(tmp_path / "ds2", 1, "packed", 3, 5, "train", _cfg("gamma"), progress=False)
    assert (again[0] / "objects.json").read_text() == (paths[0] / "objects.json").read_text()


@pytest.mark.parametrize("noise", ["none", "gaussian", "gamma"])
def test_depth_noise_models_keep_holes(noise):
    from mrgpd.sim.camera import apply_depth_noise

    cfg = with_values(_cfg(noise), {"camera.gp_rate": 1.0}).camera
    depth = np.full((48, 64), 0.6, np.float32)
    depth[:, :8] = 0.0
    out, scale = apply_depth_noise(depth, cfg, np.random.default_rng(0))
    assert (scale == 1.0) == (noise != "gamma")
    assert out.dtype == np.float32 and out.shape == depth.shape
    assert np.all(out[:, :8] == 0)
    if noise == "none":
        np.testing.assert_array_equal(out, depth)
    else:
        err = out[:, 8:] - 0.6
        assert 1e-4 < np.abs(err).max() < 0.1
    again, _ = apply_depth_noise(depth, cfg, np.random.default_rng(0))
    np.testing.assert_array_equal(out, again)  # seeded


def test_bad_split_is_an_input_error():
    from mrgpd.errors import InputError

    with World(_cfg(), seed=0) as w, pytest.raises(InputError, match="split"):
        w.reset_scene("packed", 2, "validation")


@pytest.mark.parametrize("overshoot, success", [(0.0, False), (0.04, True)])
def test_shallow_grasp_reaches_the_object_with_an_overshoot(overshoot, success):
    """A grasp planned 4.5 cm too shallow (the object farther than it looked): the fingertips
    stop 5 mm above the box. Aiming the guarded approach past the pose lets it go on to contact."""
    cfg = with_values(_cfg(), {"sim.approach_overshoot": overshoot})
    with World(cfg, seed=0) as w:
        iid = _lone(w, "box")
        T, width = top_down_grasp(w.object_mesh(iid), w.gripper)
        T[:3, 3] -= 0.045 * T[:3, 2]
        outcome = w.execute_grasp(T, width)
    assert outcome.success == success
    if success:
        assert outcome.instance_id == iid and outcome.approach_short_m < -0.005  # went past the pose
    else:
        assert outcome.reason == "no_contact" and abs(outcome.approach_short_m) < 0.005
