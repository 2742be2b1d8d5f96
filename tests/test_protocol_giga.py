"""sim.protocol giga: GIGA's clutter-removal protocol, element by element (camera, scene scales,
noise, executor, the Panda mesh hand, the declutter formula, the preset and --seeds)."""
from __future__ import annotations

import numpy as np
import pybullet
import pytest
import trimesh

from mrgpd.config import Config, load_config, with_values
from mrgpd.errors import InputError
from mrgpd.geometry import invert, make_transform, transform_points
from mrgpd.gripper import GripperGeometry
from mrgpd.sim import World, top_down_grasp
from mrgpd.sim.hand import pose_from_pybullet


def _giga(noise: str = "none", *overrides: str) -> Config:
    return load_config(None, ["sim.protocol=giga", f"camera.noise={noise}", *overrides])


def _lone_box(world: World, xy=(0.0, 0.0)) -> int:
    spec = next(s for s in world.object_set.instances("train") if s.label == "box")
    z = -world._lowest_z(spec, np.eye(3)) + 0.001
    iid = world.add_object(spec, make_transform(np.eye(3), [xy[0], xy[1], z]))
    world.settle()
    return iid


# ---- the preset -----------------------------------------------------------------------------
def test_preset_sits_under_the_users_settings():
    cfg = load_config(None, ["sim.protocol=giga", "sim.drop_height=0.3"])
    assert cfg.gripper == "panda_mesh" and cfg.camera.gp_interpolation == "bilinear"
    assert cfg.sim.approach_overshoot == 0.0 and cfg.sim.contact_backoff == 0.0 and cfg.sim.success_hold_s == 0.0
    assert cfg.sim.drop_height == 0.3                    # --set wins over the preset
    assert load_config(None, []).sim.protocol == "mrgpd" and Config().gripper == "panda"
    with pytest.raises(InputError, match="sim.protocol"):
        load_config(None, ["sim.protocol=vgn"])


def test_executor_departures_are_refused_under_giga():
    with World(_giga("none", "sim.contact_backoff=0.003"), seed=0) as w, pytest.raises(InputError, match="contact_backoff"):
        w.execute_grasp(make_transform(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.05]), 0.05)


# ---- camera ---------------------------------------------------------------------------------
def test_camera_is_fixed_across_attempts_within_a_round():
    with World(_giga(), seed=3) as w:
        w.reset_scene("packed", 3, "test")
        first = w.render().T_world_camera
        iid = w.objects()[0].instance_id
        T, width = top_down_grasp(w.object_mesh(iid), w.gripper)
        w.execute_grasp(T, width)
        np.testing.assert_array_equal(w.render().T_world_camera, first)
        w.reset_scene("pile", 3, "test")
        np.testing.assert_array_equal(w.render().T_world_camera, first)  # GIGA's one side view
    # GIGA's side view: 0.6 m from the point 5 cm above the table centre, 60 degrees from vertical.
    target = np.array([0.0, 0.0, 0.05])
    eye = first[:3, 3]
    assert np.linalg.norm(eye - target) == pytest.approx(0.6)
    assert np.degrees(np.arccos((eye - target)[2] / 0.6)) == pytest.approx(60.0)
    assert first[:3, 2] @ (target - eye) / 0.6 == pytest.approx(1.0)  # looking at it
    with World(Config(), seed=3) as w:  # our default draws an azimuth at every view
        w.reset_scene("packed", 3, "test")
        assert not np.allclose(w.render().T_world_camera, w.render().T_world_camera)


def test_round_draw_keeps_one_azimuth_per_scene():
    cfg = with_values(Config(), {"camera.azimuth_draw": "round"})
    with World(cfg, seed=1) as w:
        w.reset_scene("packed", 2, "test")
        a, b = w.render().T_world_camera, w.render().T_world_camera
        np.testing.assert_array_equal(a, b)
        w.reset_scene("packed", 2, "test")
        assert not np.allclose(w.render().T_world_camera, a)


# ---- scenes ---------------------------------------------------------------------------------
@pytest.mark.parametrize("scene_type, lo, hi", [("packed", 0.7, 0.9), ("pile", 0.8, 1.0)])
def test_object_scales_follow_gigas_ranges(scene_type, lo, hi):
    factors = []
    for seed in range(2):
        with World(_giga(), seed=seed) as w:
            for o in w.reset_scene(scene_type, 4, "test"):
                base = next(s.scale for s in w.object_set.instances("test") if s.mesh_ref == o.mesh)
                factors.append(o.scale / base)
    assert len(factors) >= 4 and all(lo <= f <= hi for f in factors)
    assert np.ptp(factors) > 0.02  # drawn, not one value
    with World(Config(), seed=0) as w:  # ours are not scaled
        assert all(o.scale == 1.0 for o in w.reset_scene(scene_type, 3, "test"))


def test_packed_scene_is_gigas_middle_square():
    with World(_giga(), seed=0) as w:
        objects = w.reset_scene("packed", 5, "test")
        xy = np.array([o.T_world_object[:2, 3] for o in objects])
    assert np.all(np.abs(xy) <= 0.07 + 0.01)  # centres drawn in the middle 14 cm (they may shift on settling)


# ---- noise ----------------------------------------------------------------------------------
def test_gp_noise_is_upsampled_bilinearly_as_giga():
    from scipy import ndimage

    from mrgpd.sim.camera import apply_depth_noise

    cfg = with_values(_giga("gamma"), {"camera.gp_rate": 1.0}).camera
    depth = np.full((48, 64), 0.6, np.float32)
    out, scale = apply_depth_noise(depth, cfg, np.random.default_rng(0))
    rng = np.random.default_rng(0)  # the same draws, in the same order
    s = np.float32(rng.gamma(1000.0, 1.0 / 1000.0))
    rng.random()
    coarse = rng.normal(0.0, 0.005, (12, 16)).astype(np.float32)
    expected = depth * s + ndimage.zoom(coarse, 4.0, order=1)
    assert scale == pytest.approx(float(s))
    np.testing.assert_allclose(out, expected, atol=1e-6)


# ---- executor -------------------------------------------------------------------------------
def _trace(world):
    """Record the executor's steps, hand targets and finger commands, in order."""
    log = []
    step, set_target, close = world.step, world.hand.set_target, world.hand.close

    def _step(n=1):
        log.append(("step", n))
        step(n)

    def _set_target(T):
        log.append(("target", np.asarray(T).copy()))
        set_target(T)

    def _close(speed=0.05):
        log.append(("close", speed))
        close(speed)

    world.step, world.hand.set_target, world.hand.close = _step, _set_target, _close
    return log


def test_gigas_executor_has_no_overshoot_no_backoff_no_hold():
    with World(_giga(), seed=0) as w:
        iid = _lone_box(w)
        T, width = top_down_grasp(w.object_mesh(iid), w.gripper)
        T[:3, 3] -= 0.01 * T[:3, 2]  # 1 cm shallow: the fingers reach the pose without touching
        log = _trace(w)
        outcome = w.execute_grasp(T, width)
    assert outcome.success and outcome.instance_id == iid
    i_close = next(i for i, e in enumerate(log) if e[0] == "close")
    approach = [e[1] for e in log[:i_close] if e[0] == "target"]
    depth = np.array([(A[:3, 3] - T[:3, 3]) @ T[:3, 2] for A in approach])
    assert depth.max() == pytest.approx(0.0, abs=1e-9)        # aimed at the pose, never past it
    assert np.all(np.diff(depth) > 0)                          # straight in: no backing off
    per_waypoint = log[1]  # every waypoint is held alike (4 steps of 1/240 s for 2 mm at 0.1 m/s)
    assert log[0][0] == "target" and per_waypoint[0] == "step" and per_waypoint[1] in (4, 5)
    assert log[i_close - 1] == per_waypoint and log[i_close + 1] == ("step", 120)  # 0.5 s closing
    lift = [i for i, e in enumerate(log) if e[0] == "target" and i > i_close]
    T_last = log[lift[-1]][1]
    assert (T[:3, 3] - T_last[:3, 3]) @ T[:3, 2] == pytest.approx(0.1, abs=0.002)  # 10 cm from the grasp pose
    # after the retreat's last waypoint: its 4 steps, then at once the success test, then settling
    # (GIGA's remove_and_wait: 60 steps at a time) -- no 0.25 s hold, no catch-up steps
    assert log[lift[-1] + 1][0] == "step" and log[lift[-1] + 1][1] in (4, 5)
    assert all(e == ("step", 60) for e in log[lift[-1] + 2:])


def test_gigas_pregrasp_test_never_fires_and_the_hand_halts_at_first_contact():
    with World(_giga(), seed=0) as w:
        iid = _lone_box(w)
        T, width = top_down_grasp(w.object_mesh(iid), w.gripper)
        T[2, 3] = -0.03  # fingertips well below the table top: the pre-grasp pose is in the box
        outcome = w.execute_grasp(T, width)
    assert outcome.reason != "collision_pregrasp"
    assert outcome.approach_short_m > 0.01  # stopped where it touched, short of the pose
    cfg = Config()
    with World(cfg, seed=0) as w:  # ours tests the pre-grasp pose
        iid = _lone_box(w)
        T, width = top_down_grasp(w.object_mesh(iid), w.gripper)
        T[:3, 3] += 0.1 * T[:3, 2]  # 10 cm too deep: the pre-grasp pose holds the box
        assert w.execute_grasp(T, width).reason == "collision_pregrasp"


# ---- the Panda mesh hand --------------------------------------------------------------------
def test_panda_mesh_hand_uses_the_meshes_and_the_sampler_boxes_enclose_them():
    g = GripperGeometry.load("panda_mesh")
    m = g.collision_meshes
    assert m is not None and m.palm.name == "hand.obj" and m.finger.name == "finger.obj"
    assert "franka_panda/meshes/collision" in m.palm.as_posix() and m.palm.is_file() and m.finger.is_file()
    meshes = {str(p): trimesh.load(p, force="mesh") for p in (m.palm, m.finger)}
    assert all(len(mesh.vertices) > 50 for mesh in meshes.values())
    cfg = _giga()
    with World(cfg, seed=0) as w:
        assert w.gripper == g
        T_world_grasp = make_transform(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.3])
        for opening in (0.08, 0.03):
            w.hand.spawn(T_world_grasp, opening)
            c, body = w.client, w.hand.body
            assert w.hand.gap() == pytest.approx(opening)
            T_grasp_world = invert(w.hand.pose())
            inside_any = []
            for link in (-1, 0, 1):
                (shape,) = c.getCollisionShapeData(body, link)
                assert shape[2] == pybullet.GEOM_MESH
                verts = meshes[str(m.palm if link == -1 else m.finger)].vertices
                if link == -1:
                    T_world_link = pose_from_pybullet(*c.getBasePositionAndOrientation(body))
                else:
                    st = c.getLinkState(body, link, computeForwardKinematics=True)
                    T_world_link = pose_from_pybullet(st[4], st[5])
                T_link_shape = pose_from_pybullet(shape[5], shape[6])
                T_world_shape = T_world_link @ T_link_shape
                # the link's collision geometry is that mesh, there: its box is the mesh's
                lo, hi = c.getAABB(body, link)
                world_verts = transform_points(T_world_shape, verts)
                np.testing.assert_allclose(lo, world_verts.min(axis=0), atol=2e-3)
                np.testing.assert_allclose(hi, world_verts.max(axis=0), atol=2e-3)
                inside_any.append((link, transform_points(T_grasp_world, world_verts)))
            fc, fh = g.finger_boxes(opening)
            pc, ph = g.palm_box()

            def inside(pts, centre, half):
                return np.all(np.abs(pts - centre) <= half + 1e-5, axis=1)

            for link, pts in inside_any:
                in_palm = inside(pts, pc, ph)
                if link == -1:
                    assert in_palm.all()
                else:
                    finger = 1 if link == 1 else 0  # link 1 is the +y finger, box 1
                    assert np.all(in_palm | inside(pts, fc[finger], fh[finger]))
                    # and the pad lies on the box's inner face: the box is fitted, not loose
                    pad = np.abs(pts[:, 1]).min()
                    assert pad == pytest.approx(opening / 2, abs=3e-4)
            w.hand.remove()


def test_lone_box_top_down_grasp_succeeds_with_the_mesh_hand():
    with World(_giga(), seed=0) as w:
        iid = _lone_box(w)
        T, width = top_down_grasp(w.object_mesh(iid), w.gripper)
        outcome = w.execute_grasp(T, width)
    assert outcome.success and outcome.instance_id == iid


# ---- rates ----------------------------------------------------------------------------------
def _attempt(rnd, success, placed, reason=None, base_seed=None, knocked=0):
    r = {"round": rnd, "success": success, "reason": reason or ("success" if success else "slipped"),
         "objects_placed": placed, "planning_time_s": 1.0, "stage_times_s": {},
         "objects_knocked_out_in_round": knocked}
    if base_seed is not None:
        r["base_seed"] = base_seed
    return r


def test_declutter_is_successes_over_objects_with_knocked_out_apart():
    from mrgpd.eval.trials import declutter_rate, summarize

    # round 0: 5 objects, 3 lifted, 1 knocked out of the workspace (cleared 4 by the old formula);
    # round 1: 4 objects, nothing found on the first view.
    attempts = [_attempt(0, True, 5), _attempt(0, False, 5), _attempt(0, True, 5), _attempt(0, True, 5),
                _attempt(0, False, 5), _attempt(0, False, 5)]
    for r in attempts:
        r.update(objects_cleared_in_round=4, objects_knocked_out_in_round=1)
    attempts.append(dict(_attempt(1, False, 4, "no_grasp"), objects_cleared_in_round=0))
    assert declutter_rate(attempts) == pytest.approx(3 / 9)
    s = summarize(attempts, 2, Config())
    assert s["declutter_rate"] == pytest.approx(3 / 9) and s["objects_knocked_out"] == 1
    assert s["success_rate"] == pytest.approx(3 / 6) and s["objects_total"] == 9 and s["objects_cleared"] == 4
    # rounds of different base seeds with the same index are different rounds
    two = [_attempt(0, True, 5, base_seed=0), _attempt(0, True, 4, base_seed=1)]
    assert declutter_rate(two) == pytest.approx(2 / 9)


def test_binomial_interval_and_seed_statistics():
    from mrgpd.commands.sim_trials import parse_seeds
    from mrgpd.eval.trials import across_seeds, wilson_interval

    lo, hi = wilson_interval(85, 100)
    assert lo == pytest.approx(0.7672, abs=1e-4) and hi == pytest.approx(0.9069, abs=1e-4)
    assert wilson_interval(0, 0) is None
    a = across_seeds([{"success_rate": 0.8, "declutter_rate": 0.7}, {"success_rate": 0.9, "declutter_rate": 0.7}])
    assert a["success_rate"]["mean"] == pytest.approx(0.85)
    assert a["success_rate"]["std"] == pytest.approx(np.std([0.8, 0.9], ddof=1))
    assert a["declutter_rate"]["std"] == 0.0
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4] and parse_seeds("2,7") == [2, 7]
    for bad in ("4-0", "a-b", "1,1", ""):
        with pytest.raises(InputError, match="--seeds"):
            parse_seeds(bad)


@pytest.mark.parametrize("override, match", [
    ("camera.gp_interpolation=nearest", "camera.gp_interpolation"),
    ("camera.azimuth_draw=sometimes", "camera.azimuth_draw"),
    ("sim.object_scale_packed=[0.9, 0.7]", "sim.object_scale_packed"),
])
def test_bad_protocol_values_are_input_errors(override, match):
    cfg = load_config(None, ["camera.noise=gamma", override])
    with World(cfg, seed=0) as w, pytest.raises(InputError, match=match):
        w.reset_scene("packed", 2, "test")
        w.render()


@pytest.mark.parametrize("aim_past, use, success", [(0.0, True, False), (0.05, True, True), (0.05, False, False)])
def test_gigas_executor_takes_the_planners_guarded_overshoot(aim_past, use, success):
    """A grasp planned 4 cm too shallow (the scene farther than measured): GIGA's executor at the
    pose closes on air; given the grasp's guarded overshoot it goes on to the first contact and
    holds the box; sim.use_guarded_overshoot=false is GIGA's executor given the pose alone."""
    cfg = _giga("none", f"sim.use_guarded_overshoot={str(use).lower()}")
    with World(cfg, seed=0) as w:
        iid = _lone_box(w)
        T, width = top_down_grasp(w.object_mesh(iid), w.gripper)
        T[:3, 3] -= 0.04 * T[:3, 2]
        outcome = w.execute_grasp(T, width, aim_past)
    assert outcome.success == success
    if success:
        assert outcome.instance_id == iid


def test_guarded_overshoot_is_the_range_shift_along_the_approach_twice():
    from mrgpd.candidates.depth_tolerance import guarded_overshoot

    down = make_transform(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.05])      # approach -z, at 5 cm
    up = make_transform(np.eye(3), [0.0, 0.0, 0.05])                          # approach +z: towards it
    camera = np.array([0.0, 0.3, 0.45])
    out = guarded_overshoot(np.stack([down, up]), camera, 0.03)
    assert out[0] == pytest.approx(2 * 0.03 * 0.40) and out[1] == 0.0
    assert not guarded_overshoot(np.stack([down]), None, 0.03).any()
