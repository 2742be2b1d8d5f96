import json

import cv2
import numpy as np
import open3d as o3d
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


def test_reads_the_shared_bench_cloud(shared_file):
    p, c, n = io.read_cloud(shared_file("bench/scene_cam.pcd"))
    assert p.shape == (40228, 3) and c.shape == (40228, 3)


@pytest.mark.parametrize("name", ["bench/scene_cam.pcd", "bench/scene_full.pcd", "real/krylon.pcd"])
def test_pcd_reader_matches_open3d_on_shared_clouds(name, shared_file):
    path = shared_file(name)
    p, c, n = io.read_cloud(path)
    ref = o3d.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(p, np.asarray(ref.points))
    assert (c is not None) == ref.has_colors() and (n is not None) == ref.has_normals()
    if c is not None:
        np.testing.assert_allclose(c, np.asarray(ref.colors), atol=1e-12)
    if n is not None:
        np.testing.assert_array_equal(n, np.asarray(ref.normals))


def cloud_with_attributes(n=200):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.3, 0.3, (n, 3))
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    col = rng.integers(0, 256, (n, 3)) / 255.0
    return pts, col, nrm


@pytest.mark.parametrize("suffix", [".pcd", ".ply"])
def test_cloud_round_trip_with_colours_and_normals(tmp_path, suffix):
    pts, col, nrm = cloud_with_attributes()
    io.write_cloud(tmp_path / f"c{suffix}", pts, col, nrm)
    p, c, n = io.read_cloud(tmp_path / f"c{suffix}")
    tol = 1e-7 if suffix == ".pcd" else 0.0   # PCD stores float32 (PCL's PointXYZ), PLY double
    np.testing.assert_allclose(p, pts, atol=tol)
    np.testing.assert_allclose(n, nrm, atol=tol)
    np.testing.assert_allclose(c, col, atol=1e-12)
    # others (PCL, Open3D) read what we write
    ref = o3d.io.read_point_cloud(str(tmp_path / f"c{suffix}"))
    np.testing.assert_allclose(np.asarray(ref.points), p, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ref.colors), c, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ref.normals), n, atol=1e-12)


@pytest.mark.parametrize("ascii_", [True, False])
@pytest.mark.parametrize("suffix", [".pcd", ".ply"])
def test_reads_what_open3d_writes_ascii_and_binary(tmp_path, ascii_, suffix):
    pts, col, nrm = cloud_with_attributes()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors, pcd.normals = o3d.utility.Vector3dVector(col), o3d.utility.Vector3dVector(nrm)
    path = tmp_path / f"o{suffix}"
    assert o3d.io.write_point_cloud(str(path), pcd, write_ascii=ascii_)
    ref = o3d.io.read_point_cloud(str(path))
    p, c, n = io.read_cloud(path)
    np.testing.assert_allclose(p, np.asarray(ref.points), atol=1e-12)
    np.testing.assert_allclose(c, np.asarray(ref.colors), atol=1e-12)
    np.testing.assert_allclose(n, np.asarray(ref.normals), atol=1e-12)


def pcd_text(fields, sizes, types, counts, rows, data="ascii"):
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {sizes}\nTYPE {types}\nCOUNT {counts}\n"
            f"WIDTH {len(rows)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(rows)}\nDATA {data}\n")
    return head + "".join(r + "\n" for r in rows)


def test_pcd_skips_other_fields_by_their_size_and_count(tmp_path):
    # A histogram of COUNT 3 and a 1-byte field before the coordinates; rgb as a U 4 integer.
    rgb = (10 << 16) | (20 << 8) | 30
    rows = [f"7 8 9 {i} 0.{i} {i + 1.0} {i + 2.0} {rgb} 5" for i in range(4)]
    (tmp_path / "a.pcd").write_text(pcd_text("hist label x y z rgb curvature", "4 1 4 4 4 4 4",
                                             "F U F F F U F", "3 1 1 1 1 1 1", rows))
    p, c, n = io.read_cloud(tmp_path / "a.pcd")
    np.testing.assert_allclose(p, [[0.1 * i, i + 1.0, i + 2.0] for i in range(4)], atol=1e-7)
    np.testing.assert_allclose(c, np.tile([10, 20, 30], (4, 1)) / 255.0)
    assert n is None
    # The same layout in binary: records of 3*4 + 1 + 5*4 = 33 bytes.
    rec = np.zeros(4, dtype=np.dtype([("hist", "<f4", 3), ("label", "u1"), ("x", "<f4"), ("y", "<f4"),
                                      ("z", "<f4"), ("rgb", "<u4"), ("curvature", "<f4")]))
    assert rec.dtype.itemsize == 33
    rec["x"], rec["y"], rec["z"], rec["rgb"], rec["label"] = p[:, 0], p[:, 1], p[:, 2], rgb, 200
    head = pcd_text("hist label x y z rgb curvature", "4 1 4 4 4 4 4", "F U F F F U F", "3 1 1 1 1 1 1",
                    [""] * 4, data="binary").rsplit("DATA binary\n", 1)[0] + "DATA binary\n"
    (tmp_path / "b.pcd").write_bytes(head.encode() + rec.tobytes())
    pb, cb, _ = io.read_cloud(tmp_path / "b.pcd")
    np.testing.assert_allclose(pb, p, atol=1e-7)   # binary holds float32; ASCII text parses to float64
    np.testing.assert_array_equal(cb, c)


def test_pcd_separate_rgb_channels_and_nan_rows(tmp_path):
    rows = ["0 0 0 255 0 0", "nan nan nan 0 255 0", "1 1 1 0 0 255"]
    (tmp_path / "c.pcd").write_text(pcd_text("x y z r g b", "4 4 4 1 1 1", "F F F U U U", "1 1 1 1 1 1", rows))
    p, c, _ = io.read_cloud(tmp_path / "c.pcd")
    np.testing.assert_array_equal(p, [[0, 0, 0], [1, 1, 1]])
    np.testing.assert_array_equal(c, [[1, 0, 0], [0, 0, 1]])


@pytest.mark.parametrize("text, match", [
    (pcd_text("x y z", "4 4 4", "F F F", "1 1 1", ["0 0 0"], data="binary_compressed"), "binary_compressed.*binary"),
    (pcd_text("x y z", "4 4 4", "F F F", "1 1 1", ["0 0"]), "ends early"),
    (pcd_text("x y z", "4 4 4", "F F F", "1 1 1", ["0 0 zero"]), "not a number"),
    (pcd_text("x y", "4 4", "F F", "1 1", ["0 0"]), "lack x, y and z"),
    (pcd_text("x y z", "4 4", "F F F", "1 1 1", ["0 0 0"]), "SIZE"),
    (pcd_text("x y z", "4 4 3", "F F F", "1 1 1", ["0 0 0"]), "unsupported TYPE"),
    ("hello\n", "no 'DATA' header line"),
])
def test_bad_pcd_names_the_file(tmp_path, text, match):
    (tmp_path / "bad.pcd").write_text(text)
    with pytest.raises(InputError, match=match) as e:
        io.read_cloud(tmp_path / "bad.pcd")
    assert "bad.pcd" in str(e.value) and "\n" not in str(e.value)


def test_truncated_binary_pcd_and_ply(tmp_path):
    pts = np.random.default_rng(0).normal(size=(50, 3))
    for suffix in (".pcd", ".ply"):
        io.write_cloud(tmp_path / f"t{suffix}", pts)
        data = (tmp_path / f"t{suffix}").read_bytes()
        (tmp_path / f"t{suffix}").write_bytes(data[:-10])
        with pytest.raises(InputError, match="truncated"):
            io.read_cloud(tmp_path / f"t{suffix}")


def test_ascii_ply_with_faces_after_the_vertices(tmp_path):
    text = ("ply\nformat ascii 1.0\ncomment tri\nelement vertex 3\nproperty float x\nproperty float y\n"
            "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
            "0 0 0 255 255 255\n1 0 0 0 0 0\n0 1 0 51 102 153\n3 0 1 2\n")
    (tmp_path / "m.ply").write_text(text)
    p, c, n = io.read_cloud(tmp_path / "m.ply")
    np.testing.assert_array_equal(p, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_allclose(c[2], [0.2, 0.4, 0.6])
    assert n is None
