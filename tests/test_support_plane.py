"""The support plane, the target workspace, real-camera input formats and the real frames."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from mrgpd import io
from mrgpd.candidates import scene_candidates, seeded_scene_geometry
from mrgpd.candidates.collision import boxes_below_plane
from mrgpd.config import Config, parse_workspace, with_values
from mrgpd.errors import InputError
from mrgpd.geometry import CameraIntrinsics, deproject, look_at, transform_points
from mrgpd.gripper import GripperGeometry
from mrgpd.perception import estimate_normals
from mrgpd.support_plane import find_support_plane, world_frame_from_support
from mrgpd.types import ObjectCloud

CAMERA = np.array([0.0, -0.35, 0.45])
INTR = CameraIntrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)


def _box_depth(T_world_camera, box_half=(0.03, 0.02, 0.04), intr=INTR):
    """Exact depth (H,W) of a table z = 0 with a box standing on it at the origin, by ray casting."""
    H, W = intr.height, intr.width
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays_c = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1).reshape(-1, 3)
    R, c = T_world_camera[:3, :3], T_world_camera[:3, 3]
    rays = rays_c @ R.T
    t = np.full(len(rays), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_table = -c[2] / rays[:, 2]
        t = np.where(t_table > 0, t_table, t)
        lo = np.array([-box_half[0], -box_half[1], 0.0]) - c
        hi = np.array([box_half[0], box_half[1], 2 * box_half[2]]) - c
        t1, t2 = lo / rays, hi / rays
        tn = np.nanmax(np.minimum(t1, t2), axis=1)
        tf = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tn <= tf) & (tn > 0)
    t = np.where(hit & (tn < t), tn, t)
    depth = (t * rays_c[:, 2]).reshape(H, W)
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)


def _scene(noise: float, seed: int = 0):
    """World points of a box on a table seen from CAMERA (the table behind and under the box hidden), with
    Gaussian range noise of `noise` m; and the box's points."""
    T = look_at(CAMERA, np.zeros(3), up=(0.0, 0.0, 1.0))
    intr = CameraIntrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)
    depth = _box_depth(T, intr=intr)
    rng = np.random.default_rng(seed)
    depth = np.where(depth > 0, depth + rng.normal(0.0, noise, depth.shape), 0.0).astype(np.float32)
    pts, _ = deproject(depth, intr)
    pts = transform_points(T, pts)
    keep = np.all(np.abs(pts[:, :2]) < 0.15, axis=1)
    pts = pts[keep]
    box = pts[:, 2] > 0.01
    return pts, box


def _candidates_on_box(noise: float, cfg: Config):
    points, box = _scene(noise)
    normals = estimate_normals(points, CAMERA, 0.015, 30, workers=1)
    obj = ObjectCloud(1, "box", points[box], normals[box], np.full(int(box.sum()), -1), 1.0, "world")
    geometry = seeded_scene_geometry(points, cfg.candidates, cfg.perception, 0, CAMERA, up=np.array([0.0, 0.0, 1.0]))
    gripper = GripperGeometry.load("panda")
    grasps = scene_candidates([obj], points, gripper, cfg.candidates, cfg.perception, 0, CAMERA, scene=geometry)
    return grasps, geometry, gripper, points


def test_noisy_table_is_found_and_no_grasp_goes_through_the_hidden_table():
    cfg = Config()
    grasps, geometry, gripper, _ = _candidates_on_box(0.003, cfg)   # 3 mm: the old fixed-band test refused it
    assert geometry.support.found, geometry.support.reason
    assert abs(geometry.support.plane[2]) > 0.99 and abs(geometry.support.plane[3]) < 0.003
    assert geometry.support.band > cfg.perception.table_distance  # the band grew with the noise
    assert len(grasps) > 0
    assert not boxes_below_plane(grasps.poses, gripper, np.array([0.0, 0.0, 1.0, 0.0]), 0.0).any()


def test_refused_table_keeps_hands_above_the_lowest_points():
    cfg = with_values(Config(), {"perception.table_min_fraction": 0.99})  # no plane holds that: the table is refused
    grasps, geometry, gripper, points = _candidates_on_box(0.003, cfg)
    s = geometry.support
    assert not s.found and s.reason and s.plane is None
    assert s.warning() and "no support plane" in s.warning()
    assert s.floor is not None and s.floor[2] > 0.99
    assert -s.floor[3] <= np.percentile(points[:, 2], 1)        # the floor is at the lowest observed points
    assert len(grasps) > 0
    assert not boxes_below_plane(grasps.poses, gripper, s.floor, 0.0).any()
    assert not boxes_below_plane(grasps.poses, gripper, np.array([0.0, 0.0, 1.0, 0.012]), 0.0).any()
    doc = s.to_json()
    assert doc["found"] is False and doc["reason"]


def test_a_plane_cut_through_a_curved_surface_is_refused():
    rng = np.random.default_rng(1)
    th = rng.uniform(0, np.pi, 20000)
    z = rng.uniform(-0.1, 0.1, 20000)
    cyl = np.stack([0.3 * np.cos(th), z, 0.3 * np.sin(th) + 0.5], axis=1)   # a wide half-cylinder, no plane
    s = find_support_plane(cyl, rng, 0.005, 0.2, viewpoint=np.array([0.0, 0.0, 1.5]))
    assert not s.found


def test_bin_floor_not_the_pile_top():
    """A big flat top of a pile above a bin floor: the floor, just below and parallel, is the support."""
    rng = np.random.default_rng(2)
    floor = np.c_[rng.uniform(-0.2, 0.2, (6000, 2)), rng.normal(0, 0.001, 6000)]
    top = np.c_[rng.uniform(-0.1, 0.1, (8000, 2)), 0.06 + rng.normal(0, 0.001, 8000)]
    floor = floor[np.any(np.abs(floor[:, :2]) > 0.1, axis=1)]
    walls = np.c_[rng.uniform(-0.2, 0.2, 2000), np.full(2000, 0.2), rng.uniform(0, 0.1, 2000)]
    pts = np.r_[floor, top, walls]
    s = find_support_plane(pts, np.random.default_rng(0), 0.005, 0.1, viewpoint=np.array([0.0, 0.0, 0.8]),
                           up=np.array([0.0, 0.0, 1.0]))
    assert s.found and abs(s.plane[3]) < 0.003, s


def test_workspace_box_parsing():
    assert parse_workspace("-0.2,-0.2,0,0.2,0.2,0.3", "--workspace") == [-0.2, -0.2, 0.0, 0.2, 0.2, 0.3]
    assert parse_workspace(None, "x") is None
    for bad in ("1,2,3", "0,0,0,-1,1,1", "a,b,c,d,e,f", "0,0,0,1,1,nan"):
        with pytest.raises(InputError):
            parse_workspace(bad, "--workspace")


def test_fingers_in_view_get_no_grasp_outside_the_workspace():
    """A box in the workspace, a 'finger' (another box) outside it: grasps only inside, the finger an obstacle."""
    from mrgpd.pipeline import GraspPipeline

    rng = np.random.default_rng(3)
    table = np.c_[rng.uniform(-0.3, 0.3, (20000, 2)), np.zeros(20000)]

    def box(cx, cy):
        g = rng.uniform(-1, 1, (4000, 3)) * [0.02, 0.02, 0.03] + [cx, cy, 0.03]
        return g[np.any(np.abs(np.abs(g - [cx, cy, 0.03]) - [0.02, 0.02, 0.03]) < 0.002, axis=1)]

    obj, finger = box(0.0, 0.0), box(0.22, 0.0)
    pts = np.r_[table, obj, finger]
    T_world_camera = look_at(np.array([0.0, 0.0, 0.6]), np.zeros(3), up=(0.0, 1.0, 0.0))
    points_camera = transform_points(np.linalg.inv(T_world_camera), pts)
    cfg = with_values(Config(), {"scoring.kind": "antipodal", "runtime.threads": 1,
                                 "perception.workspace_min": [-0.3, -0.3, -0.06],
                                 "perception.workspace_max": [0.3, 0.3, 0.3]})
    pipeline = GraspPipeline(cfg)
    free = pipeline.run_cloud(points_camera, T_world_camera)
    assert np.any(free.candidates.poses[:, 0, 3] > 0.15)    # without the box the finger is grasped
    box_ws = [-0.1, -0.1, -0.02, 0.1, 0.1, 0.3]
    res = pipeline.run_cloud(points_camera, T_world_camera, workspace=box_ws)
    assert len(res.grasps) > 0
    pos = res.candidates.poses[:, :3, 3]
    assert np.all(np.all((pos >= box_ws[:3]) & (pos <= box_ws[3:]), axis=1))
    # the finger is still an obstacle: it is in the scene cloud every candidate was checked against
    assert np.any(res.scene.points[:, 0] > 0.2)


def _write_frame_files(tmp: Path, depth_mm: np.ndarray, intr: CameraIntrinsics):
    color = np.full(depth_mm.shape + (3,), 128, np.uint8)
    cv2.imwrite(str(tmp / "color.png"), color)
    return tmp / "color.png"


def test_every_depth_format_and_intrinsics_file_reads_to_the_same_points(tmp_path):
    T = look_at(np.array([0.0, -0.3, 0.5]), np.zeros(3), up=(0.0, 0.0, 1.0))
    depth = _box_depth(T)
    depth_mm = np.round(depth * 1000).astype(np.uint16)
    depth_m = depth_mm.astype(np.float32) / 1000
    color = _write_frame_files(tmp_path, depth_mm, INTR)
    cv2.imwrite(str(tmp_path / "d1000.png"), depth_mm)
    cv2.imwrite(str(tmp_path / "d4000.png"), depth_mm * np.uint16(4))
    np.save(tmp_path / "d.npy", depth_m)
    np.save(tmp_path / "d64.npy", depth_m.astype(np.float64))
    cam = dict(INTR.to_dict(), depth_scale=1000.0, T_world_camera=T.tolist())
    (tmp_path / "camera.json").write_text(json.dumps(cam))
    K = INTR.K
    (tmp_path / "o3d.json").write_text(json.dumps({"width": INTR.width, "height": INTR.height,
                                                   "intrinsic_matrix": K.T.reshape(-1).tolist()}))
    (tmp_path / "rs.json").write_text(json.dumps({"width": INTR.width, "height": INTR.height, "fx": INTR.fx,
                                                  "fy": INTR.fy, "ppx": INTR.cx, "ppy": INTR.cy,
                                                  "depth_scale": 0.001, "model": "brown_conrady"}))
    ref, _ = deproject(depth_m, INTR)
    reads = []
    for intr_file in ("camera.json", "o3d.json", "rs.json"):
        for depth_file, scale in (("d1000.png", None), ("d4000.png", 4000.0), ("d.npy", None), ("d64.npy", None)):
            f = io.read_rgbd_files(color, tmp_path / depth_file, tmp_path / intr_file, scale)
            pts, _ = deproject(f.depth_m, f.intrinsics)
            assert pts.shape == ref.shape and np.allclose(pts, ref, atol=1e-6), (intr_file, depth_file)
            reads.append(f.world_from_support)
    assert reads[0] is False and all(reads[4:])   # camera.json has T_world_camera; the others make one
    # a scene folder with depth.npy instead of depth.png
    scene = tmp_path / "scene"
    scene.mkdir()
    cv2.imwrite(str(scene / "color.png"), cv2.imread(str(color)))
    np.save(scene / "depth.npy", depth_m)
    (scene / "camera.json").write_text(json.dumps(cam))
    pts, _ = deproject(io.read_scene(scene).depth_m, INTR)
    assert np.allclose(pts, ref, atol=1e-6)
    # .exr: through OpenCV's OpenEXR codec where it has one, else a clear refusal
    exr = tmp_path / "d.exr"
    try:
        ok = cv2.imwrite(str(exr), depth_m)
    except cv2.error:
        ok = False
    if ok:
        f = io.read_rgbd_files(color, exr, tmp_path / "camera.json")
        assert np.allclose(deproject(f.depth_m, f.intrinsics)[0], ref, atol=1e-6)
    else:
        exr.write_bytes(b"\x76\x2f\x31\x01" + b"\0" * 64)
        with pytest.raises(InputError, match="exr"):
            io.read_rgbd_files(color, exr, tmp_path / "camera.json")
    with pytest.raises(InputError, match="Open3D"):
        (tmp_path / "bad.json").write_text(json.dumps({"foo": 1}))
        io.read_rgbd_files(color, tmp_path / "d1000.png", tmp_path / "bad.json")
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object))
    with pytest.raises(InputError):
        io.read_depth_file(tmp_path / "obj.npy")   # never unpickled


def test_camera_json_without_extrinsics_puts_the_table_at_z0():
    T = look_at(np.array([0.05, -0.3, 0.5]), np.zeros(3), up=(0.0, 0.0, 1.0))
    depth = _box_depth(T)
    T_made, support = world_frame_from_support(depth, INTR)
    assert support.found and np.allclose(support.plane, [0.0, 0.0, 1.0, 0.0], atol=1e-9)   # that fit, in the world
    pts, _ = deproject(depth, INTR)
    true_z = transform_points(T, pts)[:, 2]
    made = transform_points(T_made, pts)
    table = true_z < 1e-4
    assert np.abs(made[table, 2]).max() < 1e-3
    assert np.allclose(made[~table, 2].max(), 0.08, atol=2e-3)          # the box top: 8 cm above the table
    assert np.linalg.norm(made[~table, :2].mean(axis=0)) < 0.03         # origin under the objects
    assert np.allclose(T_made[:3, 3][2], T[:3, 3][2], atol=1e-3)        # the camera's height kept


def test_world_frame_refused_without_a_plane():
    depth = np.random.default_rng(4).uniform(0.4, 0.7, (120, 160)).astype(np.float32)   # a cloud of flying pixels
    with pytest.raises(InputError, match="T_world_camera"):
        world_frame_from_support(depth, INTR)


def test_support_plane_found_on_every_real_frame(shared_file):
    frames = shared_file("real/frames")
    from mrgpd.perception import scene_cloud
    from mrgpd.pipeline import scene_support

    cfg = Config()
    for p in sorted(frames.iterdir()):
        f = io.read_scene(p)
        s = scene_support(scene_cloud(f, cfg.perception).points, cfg, 0, f.T_world_camera[:3, 3])
        assert s.found, (p.name, s.reason)
        # The frames' world was made by fitting the table (z = 0): the plane found is that table.
        assert s.plane[2] > 0.99 and abs(s.plane[3]) < 0.01, (p.name, s.plane)


def test_a_world_made_from_the_support_plane_keeps_that_plane_for_planning(tmp_path):
    """One support plane per frame: where the world frame is made from the plane (no
    T_world_camera), the planner's plane is that same fit (z = 0 exactly), not a second one."""
    import shutil

    from mrgpd.config import load_config
    from mrgpd.pipeline import GraspPipeline
    from mrgpd.support_plane import frame_in_world

    fixture = Path(__file__).parent / "fixtures" / "scene_packed"
    scene = tmp_path / "scene"
    shutil.copytree(fixture, scene)
    cam = json.loads((fixture / "camera.json").read_text())
    (scene / "camera.json").write_text(json.dumps({k: v for k, v in cam.items() if k != "T_world_camera"}))
    frame = frame_in_world(io.read_scene(scene))
    made = frame.world_support
    assert made.found and np.allclose(made.plane, [0.0, 0.0, 1.0, 0.0], atol=1e-12)
    cfg = load_config(None, ["segmentation.kind=oracle", "scoring.kind=antipodal", "candidates.num_samples=120",
                             "runtime.threads=1"])
    result = GraspPipeline(cfg).run(frame)
    assert result.support is made and len(result.grasps) >= 3
    assert result.depth_scale.source == "none"        # its world is its plane: nothing to calibrate against
