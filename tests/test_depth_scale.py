"""Depth self-calibration against a known table (mrgpd.depth_scale) and the table height's sources."""
import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from mrgpd import io
from mrgpd.config import Config, PerceptionConfig, with_values
from mrgpd.depth_scale import calibrate_frame, estimate_depth_scale, table_height_for
from mrgpd.errors import InputError
from mrgpd.sim.world import World

FIXTURE = Path(__file__).parent / "fixtures" / "scene_packed"


def scaled(frame, g):
    """The frame as a camera whose ranges are g times the truth would see it."""
    return dataclasses.replace(frame, depth_m=(frame.depth_m * np.float32(g)).astype(np.float32))


@pytest.fixture(scope="module")
def rendered():
    """A packed scene rendered without noise, and the same view through the benchmark's Gamma
    noise (its drawn scale recorded by the simulator)."""
    cfg = with_values(Config(), {"camera.noise": "gamma"})
    with World(cfg, seed=5) as w:
        w.reset_scene("packed", 4, "test")
        exact = w.render(noise=False)
        noisy = [(w.render(exact.T_world_camera), w.last_depth_scale) for _ in range(3)]
    return exact, noisy


def test_a_planted_scale_is_measured_back_within_a_third_of_a_percent(rendered):
    exact, noisy = rendered
    cfg = PerceptionConfig()
    # PyBullet's depth buffer puts the rendered table 0.8 mm above z = 0 (0.26 % of the 0.3 m
    # camera height): the scale of the noise-free render itself.
    _, base = calibrate_frame(exact, cfg)
    assert base.estimate == pytest.approx(1.0, abs=0.003)
    for g in (0.93, 0.96, 1.04, 1.08):
        frame, scale = calibrate_frame(scaled(exact, g), cfg)
        assert scale.applied and scale.source == "scene" and scale.table_height == 0.0
        assert scale.estimate == pytest.approx(g * base.estimate, rel=0.003), g
        assert scale.estimate == pytest.approx(g, rel=0.003), g
        assert scale.residual_m < 0.001 and scale.inliers > 1000
        np.testing.assert_allclose(frame.depth_m, exact.depth_m / np.float32(base.estimate), rtol=1e-3)
    # The benchmark's noise: its one scale per image, under its correlated 5 mm noise as well.
    for frame, g in noisy:
        assert calibrate_frame(frame, cfg)[1].estimate == pytest.approx(g * base.estimate, rel=0.003)


def test_a_scale_outside_the_valid_range_is_a_warning_and_not_applied(rendered):
    exact, _ = rendered
    frame = scaled(exact, 1.2)
    out, scale = calibrate_frame(frame, PerceptionConfig())
    assert not scale.applied and scale.estimate == pytest.approx(1.2, rel=0.003)
    assert "outside perception.depth_scale_range" in scale.warning
    assert out is frame                                                          # depth as measured
    wide = PerceptionConfig(depth_scale_range=[0.8, 1.25])
    assert calibrate_frame(frame, wide)[1].applied
    # A stated height with no table there: a warning, nothing applied.
    _, none = calibrate_frame(exact, PerceptionConfig(table_height=0.15))
    assert not none.applied and none.estimate is None and "no table found" in none.warning


def test_the_table_height_comes_from_the_config_then_the_input_and_can_be_withheld(rendered):
    exact, _ = rendered
    assert table_height_for(exact, PerceptionConfig()) == (0.0, "scene")          # the simulator states it
    assert table_height_for(exact, PerceptionConfig(table_height=0.01)) == (0.01, "config")
    assert table_height_for(exact, PerceptionConfig(table_prior=False)) == (None, "none")
    assert table_height_for(exact, PerceptionConfig(), table_prior=False) == (None, "none")
    unstated = dataclasses.replace(exact, table_height=None)
    assert table_height_for(unstated, PerceptionConfig()) == (None, "none")
    frame, scale = calibrate_frame(unstated, PerceptionConfig())
    assert frame is unstated and not scale.applied and scale.warning is None
    made = dataclasses.replace(exact, world_from_support=True)                    # its world is its plane
    assert table_height_for(made, PerceptionConfig(table_height=0.0)) == (None, "none")


def test_estimate_depth_scale_needs_a_camera_above_the_table():
    pts = np.random.default_rng(0).uniform(-0.2, 0.2, (2000, 3)) * [1, 1, 0]
    scale = estimate_depth_scale(pts, np.array([0.0, 0.0, 0.02]), 0.0, (0.9, 1.1))
    assert not scale.applied and "from the table's height" in scale.warning


def test_camera_json_states_the_table_height_and_the_recorder_writes_it(tmp_path):
    frame = io.read_scene(FIXTURE)
    assert frame.table_height is None                 # recorded before scenes stated it: none
    out = io.write_scene(tmp_path / "s", dataclasses.replace(frame, table_height=0.0))
    assert json.loads((out / "camera.json").read_text())["table_height"] == 0.0
    assert io.read_scene(out).table_height == 0.0
    cam = json.loads((FIXTURE / "camera.json").read_text())
    scene = tmp_path / "bad"
    shutil.copytree(FIXTURE, scene)
    for value, match in (("low", "table_height.*number"), (float("nan"), "table_height"), (1e9, "no tabletop")):
        (scene / "camera.json").write_text(json.dumps(dict(cam, table_height=value)))
        with pytest.raises(InputError, match=match):
            io.read_scene(scene)
    no_extrinsics = {k: v for k, v in cam.items() if k != "T_world_camera"}
    (scene / "camera.json").write_text(json.dumps(dict(no_extrinsics, table_height=0.0)))
    with pytest.raises(InputError, match="needs 'T_world_camera'"):
        io.read_scene(scene)


def test_depth_scale_range_is_checked():
    for bad in ([1.1, 0.9], [0.0, 1.1], [0.9], "wide", [0.95, 0.99]):
        with pytest.raises(InputError, match="depth_scale_range"):
            with_values(Config(), {"perception.depth_scale_range": bad})


# ---- the planner under a depth scale error ------------------------------------------------------
FAST_PLANNER = ["segmentation.kind=oracle", "scoring.kind=antipodal", "runtime.threads=1"]


def planner(*values):
    from mrgpd.config import load_config
    from mrgpd.pipeline import GraspPipeline

    return GraspPipeline(load_config(None, [*FAST_PLANNER, *values]))


def test_a_planted_scale_with_the_table_known_gives_the_grasps_of_the_unscaled_scene(rendered):
    exact, _ = rendered
    pipeline = planner()
    ref = pipeline.run(exact)
    low = pipeline.run(scaled(exact, 0.96))
    assert ref.depth_scale.applied and low.depth_scale.applied
    assert low.depth_scale.estimate == pytest.approx(0.96 * ref.depth_scale.estimate, rel=1e-3)
    assert len(ref.grasps) >= 3
    np.testing.assert_array_equal(low.grasps.instance_ids, ref.grasps.instance_ids)
    np.testing.assert_allclose(low.grasps.poses[:, :3, 3], ref.grasps.poses[:, :3, 3], atol=2e-3)
    # Withheld, the same frame is planned as measured: every surface 4 % nearer the camera.
    off = pipeline.run(scaled(exact, 0.96), table_prior=False)
    assert off.depth_scale.source == "none" and not off.depth_scale.applied


def test_without_a_known_table_no_chosen_hand_meets_the_true_table_at_three_percent(rendered):
    """The scale-robust choice alone (no table height): planned on the view seen 3 % short and
    3 % long, no chosen grasp's open hand, at the pose as given, reaches below the true table
    (z = 0), and those that passed the check (all but at most one of the four) are clear of the
    true objects too."""
    from mrgpd.candidates.collision import boxes_below_plane
    from mrgpd.eval.ground_truth import TABLE_PLANE_WORLD, GraspJudge, scene_ground_truth
    from mrgpd.gripper import GripperGeometry

    exact, _ = rendered
    pipeline = planner("perception.table_prior=false")
    gripper = GripperGeometry.load(Config().gripper)
    judge = GraspJudge.of_scene(scene_ground_truth(exact.objects, np.random.default_rng(0)), gripper, Config())
    for g in (0.97, 1.03):
        result = pipeline.run(scaled(exact, g))
        tolerant = result.grasps_depth_tolerant
        assert len(result.grasps) == 4 and tolerant.sum() >= 3, g
        assert not boxes_below_plane(result.grasps.poses, gripper, TABLE_PLANE_WORLD).any(), g
        assert judge.collision_free(result.grasps[tolerant]).all(), g
