"""Outputs planners read (--pose, --format) and masks from another segmenter (--masks-in), on the shipped scene."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mrgpd import formats
from mrgpd.cli import main
from mrgpd.errors import InputError
from mrgpd.geometry import invert, make_transform
from mrgpd.gripper import GripperGeometry
from mrgpd.types import GraspSet, poses_from_json

FIXTURE = Path(__file__).parent / "fixtures" / "scene_packed"
FAST = ["segmentation.kind=oracle", "scoring.kind=antipodal", "candidates.num_samples=200"]


def _detect(tmp_path, name: str, *extra: str) -> Path:
    out = tmp_path / name
    args = ["detect", str(FIXTURE), "--json", str(out), *extra]
    for s in FAST:
        args += ["--set", s]
    assert main(args) == 0
    return out


@pytest.fixture(scope="module")
def ours(tmp_path_factory):
    """Today's JSON (grasp frame, world) of the shipped scene: the reference the formats are checked on."""
    tmp = tmp_path_factory.mktemp("ours")
    doc = json.loads(_detect(tmp, "d.json").read_text())
    grasps = doc["grasps"]
    return doc, GraspSet(poses_from_json(grasps), [g["width"] for g in grasps], [g["score"] for g in grasps],
                         [g["instance_id"] for g in grasps])


def test_moveit_flange_poses_are_the_grasps_moved_by_the_files_offset(ours, tmp_path):
    doc, grasps = ours
    assert doc["pose"] == "grasp" and len(grasps) == 4
    out = _detect(tmp_path, "m.json", "--pose", "flange", "--format", "moveit")
    moveit = json.loads(out.read_text())
    assert moveit["format"] == "moveit" and moveit["pose"] == "flange"
    msgs = moveit["grasps"]
    g = GripperGeometry.load("panda")
    T_grasp_flange = g.T_grasp_frame("flange")
    assert abs(T_grasp_flange[2, 3] + 0.0834) < 1e-12  # the file's offset, not the identity
    for m, T_grasp, w, s, iid in zip(msgs, grasps.poses, grasps.widths, grasps.scores, grasps.instance_ids):
        p, q = m["grasp_pose"]["pose"]["position"], m["grasp_pose"]["pose"]["orientation"]
        T_flange = make_transform(Rotation.from_quat([q[k] for k in "xyzw"]).as_matrix(), [p[k] for k in "xyz"])
        np.testing.assert_allclose(invert(T_grasp) @ T_flange, T_grasp_flange, atol=1e-9)
        assert m["grasp_pose"]["header"]["frame_id"] == "world"
        assert m["grasp_quality"] == pytest.approx(s) and m["allowed_touch_objects"] == [f"mrgpd_object_{iid}"]
        np.testing.assert_allclose([m["pre_grasp_approach"]["direction"]["vector"][k] for k in "xyz"],
                                   T_grasp[:3, 2], atol=1e-12)
        assert m["pre_grasp_approach"]["min_distance"] <= m["pre_grasp_approach"]["desired_distance"]
        retreat = np.array([m["post_grasp_retreat"]["direction"]["vector"][k] for k in "xyz"])
        assert retreat @ T_grasp[:3, 2] < 0 or np.allclose(retreat, [0, 0, 1])  # away from the object
        assert sum(m["grasp_posture"]["points"][0]["positions"]) == pytest.approx(w)
        assert m["grasp_posture"]["joint_names"] == ["panda_finger_joint1", "panda_finger_joint2"]
    back = formats.from_moveit(msgs, g, "flange")
    np.testing.assert_allclose(back.poses, grasps.poses, atol=1e-9)
    np.testing.assert_allclose(back.widths, grasps.widths, atol=1e-12)
    np.testing.assert_array_equal(back.instance_ids, grasps.instance_ids)


def test_graspnet_npy_read_back_by_our_reader_matches_to_1e_6(ours, tmp_path):
    _, grasps = ours
    out = _detect(tmp_path, "g.npy", "--format", "graspnet", "--frame", "world")
    arr = np.load(out, allow_pickle=False)
    assert arr.shape == (4, 17) and arr.dtype == np.float32  # as graspnet-baseline's save_npy
    g = GripperGeometry.load("panda")
    np.testing.assert_allclose(arr[:, 2], g.hand_height, atol=1e-7)
    np.testing.assert_allclose(arr[:, 3], g.finger_depth / 2, atol=1e-7)
    back = formats.read_graspnet(out, g, frame="world")
    np.testing.assert_allclose(back.poses, grasps.poses, atol=1e-6)
    np.testing.assert_allclose(back.widths, grasps.widths, atol=1e-6)
    np.testing.assert_allclose(back.scores, grasps.scores, atol=1e-6)
    np.testing.assert_array_equal(back.instance_ids, grasps.instance_ids)
    # graspnetAPI's frame: approach along x, fingertips `depth` ahead of the translation.
    tips_ours = grasps.positions + g.finger_depth / 2 * grasps.approaches
    R = arr[:, 4:13].reshape(-1, 3, 3)
    np.testing.assert_allclose(arr[:, 13:16] + arr[:, 3:4] * R[:, :, 0], tips_ours, atol=1e-6)


def test_graspnet_default_frame_is_the_camera(ours, tmp_path):
    doc, grasps = ours
    out = _detect(tmp_path, "c.npy", "--format", "graspnet")
    back = formats.read_graspnet(out, GripperGeometry.load("panda"))
    assert back.frame == "camera"
    np.testing.assert_allclose(np.asarray(doc["T_world_camera"]) @ back.poses, grasps.poses, atol=1e-6)


def test_gpd_and_every_pose_through_the_document(ours):
    """GraspConfig fields and --pose for the mrgpd JSON, from one pipeline result."""
    from mrgpd.results import output_document
    from mrgpd.config import load_config, with_values
    from mrgpd.io import read_scene
    from mrgpd.pipeline import GraspPipeline

    _, grasps = ours
    cfg = load_config(None, FAST)
    frame = read_scene(FIXTURE)
    pipeline = GraspPipeline(cfg)
    result = pipeline.run(frame)
    g = pipeline.gripper
    gpd = output_document(result, frame.T_world_camera, "camera", False, "gpd", "gpd", g, cfg)
    assert gpd["header"]["frame_id"] == "camera" and [i["instance_id"] for i in gpd["grasp_info"]] == list(
        grasps.instance_ids)
    back = formats.from_gpd(gpd["grasps"], g, "camera", [i["instance_id"] for i in gpd["grasp_info"]])
    back = back.transformed(frame.T_world_camera, "world")
    np.testing.assert_allclose(back.poses, grasps.poses, atol=1e-9)
    np.testing.assert_array_equal(back.instance_ids, grasps.instance_ids)
    for c, obj in zip(gpd["grasps"], grasps.instance_ids):  # the sample is on the target's cloud
        cloud = next(o for o in result.objects if o.instance_id == obj)
        sample = np.array([c["sample"][k] for k in "xyz"])
        sample_world = frame.T_world_camera[:3, :3] @ sample + frame.T_world_camera[:3, 3]
        assert np.min(np.linalg.norm(cloud.points - sample_world, axis=1)) < 1e-9
        assert set(c) == {"position", "approach", "binormal", "axis", "width", "score", "sample"}
        assert set(c["width"]) == set(c["score"]) == {"data"} and set(c["position"]) == set("xyz")
    named = with_values(cfg, {"output.camera_frame_id": "cam_optical", "output.world_frame_id": "base"})
    gpd = output_document(result, frame.T_world_camera, "camera", False, "gpd", "gpd", g, named)
    assert gpd["header"]["frame_id"] == "cam_optical"
    for pose in ("tcp", "gpd", "graspnet", "flange"):
        doc = output_document(result, frame.T_world_camera, "world", False, "mrgpd", pose, g, cfg)
        T = poses_from_json(doc["grasps"])
        assert doc["pose"] == pose
        np.testing.assert_allclose(T, grasps.poses @ g.T_grasp_frame(pose), atol=1e-9)


def test_format_and_pose_mismatches_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(InputError, match="graspnet"):
        formats.resolve_output("graspnet", "flange", None)
    with pytest.raises(InputError, match="format"):
        formats.resolve_output("ros", None, None)
    assert formats.resolve_output("moveit", None, None) == ("flange", "world")
    assert main(["detect", str(FIXTURE), "--json", str(tmp_path / "x.json"), "--format", "graspnet"]) == 2
    err = capsys.readouterr().err
    assert ".npy" in err and len(err.strip().splitlines()) == 1


def test_graspnet_reader_refuses_bad_files(tmp_path):
    g = GripperGeometry.load("panda")
    np.save(tmp_path / "short.npy", np.zeros((3, 16)))
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    bad = np.zeros((2, 17))
    bad[:, 4:13] = np.eye(3).reshape(9)
    bad[1, 4:13] = 2 * np.eye(3).reshape(9)
    np.save(tmp_path / "rot.npy", bad)
    for name, match in (("short.npy", r"\(N,17\)"), ("obj.npy", "numeric"), ("rot.npy", "row 1"),
                        ("none.npy", "not found")):
        with pytest.raises(InputError, match=match):
            formats.read_graspnet(tmp_path / name, g)


def test_masks_from_another_segmenter_give_the_oracles_grasps(ours, tmp_path):
    """The shipped scene's instances.png with the classes of its objects.json, as a user's own
    segmenter would hand them in: the same chosen grasps as the oracle segmenter's."""
    doc, _ = ours
    labels = {str(o["instance_id"]): o["class"] for o in json.loads((FIXTURE / "objects.json").read_text())}
    (tmp_path / "labels.json").write_text(json.dumps(labels))
    out = tmp_path / "given.json"
    args = ["detect", str(FIXTURE), "--json", str(out), "--masks-in", str(FIXTURE / "instances.png"),
            "--labels", str(tmp_path / "labels.json"), "--set", "scoring.kind=antipodal",
            "--set", "candidates.num_samples=200"]  # segmentation.kind stays maskrcnn: never run
    assert main(args) == 0
    given = json.loads(out.read_text())
    assert given["grasps"] == doc["grasps"] and given["objects"] == doc["objects"]
    # A target names the given labels.
    target = doc["grasps"][1]["label"]
    assert main(args + ["--target", target]) == 0
    only = json.loads(out.read_text())["grasps"]
    assert [g["label"] for g in only] == [target] * sum(g["label"] == target for g in doc["grasps"])


def test_masks_in_bad_input(tmp_path, capsys):
    import cv2

    cv2.imwrite(str(tmp_path / "small.png"), np.ones((10, 10), np.uint16))
    (tmp_path / "l.json").write_text(json.dumps({"one": "mug"}))
    for extra, match in ((["--masks-in", str(tmp_path / "small.png")], "differs"),
                         (["--masks-in", str(FIXTURE / "instances.png"), "--labels", str(tmp_path / "l.json")],
                          "'one'"),
                         (["--labels", str(tmp_path / "l.json")], "--masks-in")):
        assert main(["detect", str(FIXTURE), "--json", str(tmp_path / "x.json"), *extra]) == 2
        err = capsys.readouterr().err
        assert match in err and len(err.strip().splitlines()) == 1, err


def test_planner_api_takes_masks_and_gives_tool_poses(ours):
    from mrgpd.config import load_config
    from mrgpd.io import read_scene
    from mrgpd.pipeline import GraspPlanner

    _, grasps = ours
    frame = read_scene(FIXTURE)
    labels = {o.instance_id: o.label for o in frame.objects}
    planner = GraspPlanner(load_config(None, ["scoring.kind=antipodal", "candidates.num_samples=200"]))
    got = planner.plan(frame, masks=frame.instances, labels=labels)
    np.testing.assert_allclose(got.poses, grasps.poses, atol=1e-12)
    np.testing.assert_allclose(planner.tool_poses(got), got.poses @ planner.pipeline.gripper.T_grasp_frame("flange"))
    with pytest.raises(InputError, match="masks"):
        planner.plan(frame, masks=np.zeros((3, 3), np.uint16))


@pytest.fixture(scope="module")
def service_url():
    import threading

    from mrgpd.config import load_config
    from mrgpd.service import GraspService, make_server

    # Mask R-CNN is never built: every request here brings its own instances.
    server = make_server(GraspService(load_config(None, FAST[1:])), "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def _post(url, body):
    import urllib.error
    import urllib.request

    req = urllib.request.Request(url + "/v1/grasps", data=json.dumps(body).encode(),
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=120) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"{}")


def _scene_body(**extra):
    import base64

    labels = {str(o["instance_id"]): o["class"] for o in json.loads((FIXTURE / "objects.json").read_text())}
    body = {k: base64.b64encode((FIXTURE / f"{k.split('_')[0]}.png").read_bytes()).decode()
            for k in ("color_png", "depth_png", "instances")}
    body.update(camera=json.loads((FIXTURE / "camera.json").read_text()), labels=labels)
    body.update(extra)
    return body


def test_service_takes_instances_and_answers_each_format(ours, service_url):
    doc, grasps = ours
    status, got = _post(service_url, _scene_body())
    assert status == 200, got
    assert got["grasps"] == doc["grasps"] and got["pose"] == "grasp"
    status, moveit = _post(service_url, _scene_body(format="moveit"))
    assert status == 200 and moveit["pose"] == "flange", moveit
    g = GripperGeometry.load("panda")
    np.testing.assert_allclose(formats.from_moveit(moveit["grasps"], g, "flange").poses, grasps.poses, atol=1e-9)
    status, named = _post(service_url, _scene_body(format="moveit", world_frame_id="panda_link0",
                                                   camera_frame_id="cam"))
    assert status == 200 and named["grasps"], named
    for m in named["grasps"]:
        assert {m["grasp_pose"]["header"]["frame_id"]} | {m[k]["direction"]["header"]["frame_id"] for k in (
            "pre_grasp_approach", "post_grasp_retreat", "post_place_retreat")} == {"panda_link0"}
    assert {o["header"]["frame_id"] for o in named["collision_objects"]} == {"panda_link0"}
    status, camera = _post(service_url, _scene_body(format="gpd", frame="camera", camera_frame_id="cam"))
    assert status == 200 and camera["header"]["frame_id"] == "cam", camera
    status, gn = _post(service_url, _scene_body(format="graspnet", frame="world"))
    assert status == 200 and len(gn["columns"]) == 17, gn
    back = GraspSet.from_graspnet_array(np.array(gn["grasps"]), g.finger_depth)
    np.testing.assert_allclose(back.poses, grasps.poses, atol=1e-6)


@pytest.mark.parametrize("extra,match", [({"format": "ros"}, "format"), ({"pose": "wrist"}, "pose"),
                                         ({"format": "gpd", "pose": "flange"}, "pose"),
                                         ({"format": "moveit", "world_frame_id": "/world"}, "world_frame_id"),
                                         ({"camera_frame_id": 3}, "camera_frame_id"),
                                         ({"instances": "!!"}, "instances"),
                                         ({"labels": {"x": "mug"}}, "labels")])
def test_service_rejects_bad_new_fields_with_422(service_url, extra, match):
    status, doc = _post(service_url, _scene_body(**extra))
    assert status == 422 and match in doc["error"], doc


def test_too_many_given_instances_is_refused_not_allocated():
    from mrgpd import io

    ids = (np.arange(480 * 640).reshape(480, 640) % 300).astype(np.uint16)
    with pytest.raises(InputError, match="MB of masks"):
        io.instance_masks_from_png(ids, None, (480, 640), "instances")
    assert len(io.instance_masks_from_png(ids % 5, None, (480, 640), "instances")) == 4


def test_detect_reports_the_depth_scale_and_no_table_prior_withholds_it(tmp_path, capsys):
    """A scene whose camera.json states its table: detect calibrates and says so; with
    --no-table-prior it plans on the depth as measured; a height with no table at it warns."""
    import shutil

    scene = tmp_path / "scene"
    shutil.copytree(FIXTURE, scene)
    cam = json.loads((FIXTURE / "camera.json").read_text())
    (scene / "camera.json").write_text(json.dumps(dict(cam, table_height=0.0)))
    base = ["detect", str(scene)] + [a for s in FAST for a in ("--set", s)]
    assert main(base + ["--json", str(tmp_path / "on.json")]) == 0
    on = json.loads((tmp_path / "on.json").read_text())["depth_scale"]
    assert on["applied"] and on["source"] == "scene" and 0.9 < on["estimate"] < 1.1
    assert main(base + ["--json", str(tmp_path / "off.json"), "--no-table-prior"]) == 0
    off = json.loads((tmp_path / "off.json").read_text())
    assert off["depth_scale"]["source"] == "none" and off["config"]["perception"]["table_prior"] is False
    capsys.readouterr()
    assert main(base + ["--json", str(tmp_path / "far.json"), "--set", "perception.table_height=0.15"]) == 0
    far = json.loads((tmp_path / "far.json").read_text())["depth_scale"]
    assert far["source"] == "config" and not far["applied"] and far["warning"]
    assert "no table found near z = 0.15" in capsys.readouterr().err
