import json

import cv2
import numpy as np
import pytest

from mrgpd import io
from mrgpd.errors import InputError
from mrgpd.geometry import CameraIntrinsics, look_at
from mrgpd.types import ObjectInfo, RGBDFrame


def make_frame(h=48, w=64):
    rng = np.random.default_rng(0)
    depth = np.full((h, w), 0.6, np.float32)
    depth[10:20, 10:30] = 0.55
    depth[0, 0] = 0.0
    inst = np.zeros((h, w), np.uint16)
    inst[10:20, 10:30] = 1
    T_obj = np.eye(4)
    T_obj[:3, 3] = [0.01, 0.02, 0.03]
    return RGBDFrame(rng.integers(0, 255, (h, w, 3), dtype=np.uint8), depth,
                     CameraIntrinsics(w, h, 50.0, 50.0, w / 2, h / 2),
                     look_at([0.3, 0.0, 0.5], [0, 0, 0]), inst,
                     [ObjectInfo(1, "box", "objects/box/box_0.obj", 1.0, T_obj)])


def test_scene_round_trip(tmp_path):
    f = make_frame()
    io.write_scene(tmp_path / "s", f)
    g = io.read_scene(tmp_path / "s")
    np.testing.assert_array_equal(g.color, f.color)
    np.testing.assert_allclose(g.depth_m, f.depth_m, atol=1e-3)
    np.testing.assert_array_equal(g.instances, f.instances)
    np.testing.assert_allclose(g.T_world_camera, f.T_world_camera)
    assert g.intrinsics == f.intrinsics
    assert g.objects[0].label == "box" and g.objects[0].instance_id == 1
    assert io.list_scenes(tmp_path) == [tmp_path / "s"]


def write(tmp_path, **edits):
    root = tmp_path / "s"
    io.write_scene(root, make_frame())
    for name, fn in edits.items():
        fn(root)
    return root


def edit_camera(**changes):
    def fn(root):
        cam = json.loads((root / "camera.json").read_text())
        cam.update(changes)
        (root / "camera.json").write_text(json.dumps(cam))
    return fn


@pytest.mark.parametrize("edit, match", [
    ({"missing": lambda r: (r / "depth.png").unlink()}, r"depth\.png: file not found"),
    ({"depth8": lambda r: cv2.imwrite(str(r / "depth.png"), np.full((48, 64), 100, np.uint8))}, "16-bit"),
    ({"zeros": lambda r: cv2.imwrite(str(r / "depth.png"), np.zeros((48, 64), np.uint16))}, "all zeros"),
    ({"size": lambda r: cv2.imwrite(str(r / "color.png"), np.zeros((40, 64, 3), np.uint8))}, "64x40"),
    ({"cx": edit_camera(cx=500.0)}, "principal point"),
    ({"wh": edit_camera(width=320, height=240)}, "does not match"),
    ({"rigid": edit_camera(T_world_camera=(np.eye(4) * 2).tolist())}, "T_world_camera.*rigid"),
    ({"nan": edit_camera(T_world_camera=[[float("nan")] * 4] * 4)}, "NaN"),
    ({"unit": edit_camera(depth_scale=1.0)}, "depth_scale"),
    ({"nofield": edit_camera(fx=None)}, "fx"),
    ({"badjson": lambda r: (r / "camera.json").write_text("{oops")}, "camera.json: not valid JSON"),
    ({"objects": lambda r: (r / "objects.json").write_text("[{\"instance_id\": 1}]")}, "objects\\[0\\].*class"),
])
def test_bad_scene_input_names_the_culprit(tmp_path, edit, match):
    root = write(tmp_path, **edit)
    with pytest.raises(InputError, match=match):
        io.read_scene(root)


def test_missing_folder_and_empty_dataset(tmp_path):
    with pytest.raises(InputError, match="not found"):
        io.read_scene(tmp_path / "nope")
    with pytest.raises(InputError, match="no scene folders"):
        io.list_scenes(tmp_path)


def test_cloud_round_trip_and_nan_points(tmp_path):
    pts = np.random.default_rng(0).normal(size=(100, 3))
    io.write_cloud(tmp_path / "c.ply", pts)
    p, c, n = io.read_cloud(tmp_path / "c.ply")
    np.testing.assert_allclose(p, pts, atol=1e-6)
    pts[:10] = np.nan
    io.write_cloud(tmp_path / "d.pcd", pts)
    p, _, _ = io.read_cloud(tmp_path / "d.pcd")
    assert len(p) == 90 and np.all(np.isfinite(p))
    with pytest.raises(InputError, match="not found"):
        io.read_cloud(tmp_path / "none.pcd")
    with pytest.raises(InputError, match="unsupported"):
        io.read_cloud(tmp_path / "c.xyz")


def test_reads_the_shared_bench_cloud():
    from pathlib import Path
    path = Path(__file__).resolve().parents[2] / "shared" / "bench" / "scene_cam.pcd"
    if not path.exists():
        pytest.skip("shared bench cloud not present")
    p, c, n = io.read_cloud(path)
    assert p.shape == (40228, 3) and c.shape == (40228, 3)
