"""Gripper presets: the tool frames each file states, and each hand grasping and lifting in PyBullet."""
from __future__ import annotations

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from mrgpd.errors import InputError
from mrgpd.geometry import invert, make_transform
from mrgpd.gripper import GripperGeometry, gripper_path
from mrgpd.types import GraspSet

PRESETS = ["panda", "robotiq_2f85", "robotiq_2f140", "generic"]


def _file_offset(name: str) -> np.ndarray:
    """T_grasp_flange as the YAML states it, computed apart from mrgpd.gripper (scipy's extrinsic
    xyz Euler angles are URDF's roll-pitch-yaw)."""
    d = yaml.safe_load(gripper_path(name).read_text())
    xyz = d.get("flange_xyz", [0.0, 0.0, -d["finger_depth"] / 2 - d["palm_depth"]])
    R = Rotation.from_euler("xyz", d.get("flange_rpy", [0.0, 0.0, 0.0])).as_matrix()
    return make_transform(R, np.array(xyz, dtype=np.float64))


def _random_grasps(n: int, seed: int = 0) -> GraspSet:
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix()
    return GraspSet(make_transform(R, rng.uniform(-0.3, 0.3, (n, 3))), rng.uniform(0.01, 0.08, n),
                    rng.uniform(0, 1, n), rng.integers(1, 5, n))


@pytest.mark.parametrize("name", PRESETS)
def test_flange_pose_and_grasp_pose_differ_by_the_files_offset(name):
    g = GripperGeometry.load(name)
    grasps = _random_grasps(20)
    T_flange = grasps.poses_as("flange", g)
    offset = _file_offset(name)
    np.testing.assert_allclose(invert(grasps.poses[0]) @ T_flange[0], offset, atol=1e-12)
    np.testing.assert_allclose(np.einsum("nij,njk->nik", np.linalg.inv(grasps.poses), T_flange),
                               np.broadcast_to(offset, (20, 4, 4)), atol=1e-12)
    back = GraspSet.from_poses_as(T_flange, "flange", g, grasps.widths)
    np.testing.assert_allclose(back.poses, grasps.poses, atol=1e-12)
    # The flange lies behind the fingers, along -approach, at least a palm behind the grasp centre.
    assert offset[2, 3] <= -(g.finger_depth / 2 + g.palm_depth) + 1e-9


def test_panda_flange_is_frankas_urdf_offset():
    """Franka's panda_hand URDF: hand 45 deg about the flange z, TCP 0.1034 m from the flange, the
    finger joints 0.0584 m; our finger base is finger_depth / 2 behind the grasp origin."""
    g = GripperGeometry.load("panda")
    T_flange_grasp = invert(g.T_grasp_frame("flange"))
    np.testing.assert_allclose(T_flange_grasp[:3, 3], [0, 0, 0.0584 + g.finger_depth / 2], atol=1e-9)
    np.testing.assert_allclose(T_flange_grasp[:3, :3], Rotation.from_euler("z", -45, degrees=True).as_matrix(),
                               atol=1e-8)
    T_flange_tcp = T_flange_grasp @ g.T_grasp_frame("tcp")
    np.testing.assert_allclose(T_flange_tcp[:3, 3], [0, 0, 0.1034], atol=1e-9)


def test_gpd_and_graspnet_frames_match_the_converters():
    g = GripperGeometry.load("panda")
    grasps = _random_grasps(10, seed=1)
    gpd = grasps.to_gpd(g.base_to_grasp_center)
    T_gpd = grasps.poses_as("gpd", g)
    np.testing.assert_allclose(T_gpd[:, :3, 3], gpd["position"], atol=1e-12)
    np.testing.assert_allclose(T_gpd[:, :3, 0], gpd["approach"], atol=1e-12)
    np.testing.assert_allclose(T_gpd[:, :3, 1], gpd["binormal"], atol=1e-12)
    np.testing.assert_allclose(T_gpd[:, :3, 2], gpd["axis"], atol=1e-12)
    arr = grasps.to_graspnet_array(g.finger_depth, g.hand_height)
    T_gn = grasps.poses_as("graspnet", g)
    np.testing.assert_allclose(T_gn[:, :3, :3].reshape(-1, 9), arr[:, 4:13], atol=1e-12)
    np.testing.assert_allclose(T_gn[:, :3, 3], arr[:, 13:16], atol=1e-12)


@pytest.mark.parametrize("field,value", [("flange_xyz", [0, 0]), ("flange_rpy", "up"), ("joint_names", []),
                                         ("tcp_xyz", [0, 0, float("nan")])])
def test_bad_tool_frame_field_is_a_one_line_error(tmp_path, field, value):
    d = yaml.safe_load(gripper_path("panda").read_text())
    d[field] = value
    p = tmp_path / "hand.yaml"
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(InputError, match=field):
        GripperGeometry.load(p)


def test_unknown_pose_is_an_input_error():
    with pytest.raises(InputError, match="pose"):
        GripperGeometry.load("panda").T_grasp_frame("wrist")


@pytest.mark.parametrize("name", PRESETS)
def test_each_preset_grasps_and_lifts_a_box_in_simulation(name):
    """The sampler's boxes and the simulated hand both from the preset: planned on the rendered
    view (oracle masks, antipodal scores), executed in PyBullet, the box lifted."""
    from mrgpd.config import load_config
    from mrgpd.pipeline import GraspPipeline
    from mrgpd.sim import World

    cfg = load_config(None, ["segmentation.kind=oracle", "scoring.kind=antipodal", "candidates.num_samples=200",
                             f"gripper={name}", "camera.noise=none", "runtime.threads=1"])
    with World(cfg, seed=0) as w:
        assert w.gripper.name == name and w.hand.gripper.name == name
        spec = next(s for s in w.object_set.instances("train") if s.label == "box")
        iid = w.add_object(spec, make_transform(np.eye(3), [0.0, 0.0, -w._lowest_z(spec, np.eye(3)) + 0.001]))
        w.settle()
        pipeline = GraspPipeline(cfg)
        assert pipeline.gripper.name == name
        grasps = pipeline.run(w.render()).grasps
        assert len(grasps) == 1 and grasps.widths[0] <= w.gripper.max_width
        outcome = w.execute_grasp(grasps.poses[0], grasps.widths[0])
    assert outcome.success and outcome.instance_id == iid, outcome


def test_gripper_flag_on_detect_and_the_other_commands(tmp_path, capsys):
    import json
    from pathlib import Path

    from mrgpd.cli import build_parser, main
    from mrgpd.formats import from_moveit

    fixture = Path(__file__).parent / "fixtures" / "scene_packed"
    out = tmp_path / "m.json"
    assert main(["detect", str(fixture), "--json", str(out), "--format", "moveit", "--gripper", "robotiq_2f85",
                 "--set", "segmentation.kind=oracle", "--set", "scoring.kind=antipodal",
                 "--set", "candidates.num_samples=200"]) == 0
    doc = json.loads(out.read_text())
    assert doc["config"]["gripper"] == "robotiq_2f85" and len(doc["grasps"]) >= 1
    g = GripperGeometry.load("robotiq_2f85")
    grasps = from_moveit(doc["grasps"], g, "flange")
    for m, w in zip(doc["grasps"], grasps.widths):
        assert m["grasp_posture"]["joint_names"] == ["finger_joint"] and 0 < w <= g.max_width
    # The flange is the 2F-85 file's 0.144 m behind the grasp centre, along the approach.
    p = np.array([[m["grasp_pose"]["pose"]["position"][k] for k in "xyz"] for m in doc["grasps"]])
    np.testing.assert_allclose(np.linalg.norm(p - grasps.positions, axis=1), 0.144, atol=1e-9)
    parser = build_parser()
    for command in (["evaluate", "x", "--json", "y"], ["sim-trials", "--json", "y"], ["serve"], ["demo"]):
        assert parser.parse_args(command + ["--gripper", "robotiq_2f140"]).gripper == "robotiq_2f140"
    assert main(["detect", str(fixture), "--json", str(tmp_path / "x.json"), "--gripper", "no_such_hand"]) == 2
    err = capsys.readouterr().err
    assert "no_such_hand" in err and len(err.strip().splitlines()) == 1
