import numpy as np

from mrgpd.config import PerceptionConfig
from mrgpd.geometry import CameraIntrinsics, look_at
from mrgpd.perception import estimate_normals, object_clouds, scene_cloud, voxel_downsample
from mrgpd.types import InstanceMasks, RGBDFrame


def table_frame():
    """A camera 0.5 m straight above a table (z = 0), with a 4 cm tall block under the centre."""
    h, w = 120, 160
    intr = CameraIntrinsics(w, h, 150.0, 150.0, w / 2, h / 2)
    T_world_camera = look_at([0.0, 0.0, 0.5], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    depth = np.full((h, w), 0.5, np.float32)
    depth[50:70, 70:90] = 0.46
    depth[0:3] = np.nan  # invalid readings are dropped, not propagated
    inst = np.zeros((h, w), np.uint16)
    inst[50:70, 70:90] = 1
    return RGBDFrame(np.zeros((h, w, 3), np.uint8), depth, intr, T_world_camera, inst)


def test_scene_cloud_in_world_frame_with_normals_up():
    f = table_frame()
    cfg = PerceptionConfig(voxel_size=0.0)
    cloud = scene_cloud(f, cfg)
    assert cloud.frame == "world" and np.all(np.isfinite(cloud.points))
    table = cloud.points[:, 2] < 0.01
    np.testing.assert_allclose(cloud.points[table, 2], 0.0, atol=1e-5)
    np.testing.assert_allclose(cloud.points[~table, 2], 0.04, atol=1e-4)
    # Normals face the camera, above: mostly +z on the flat parts.
    assert np.median(cloud.normals[:, 2]) > 0.99


def test_object_clouds_follow_masks_through_pixel_index():
    f = table_frame()
    cfg = PerceptionConfig(voxel_size=0.002, min_object_points=5)
    masks = InstanceMasks.from_id_image(f.instances, {1: "box"})
    clouds = object_clouds(f, masks, cfg)
    assert len(clouds) == 1 and clouds[0].label == "box"
    np.testing.assert_allclose(clouds[0].points[:, 2], 0.04, atol=1e-4)
    v, u = np.divmod(clouds[0].pixel_index, f.depth_m.shape[1])
    assert np.all((v >= 50) & (v < 70) & (u >= 70) & (u < 90))
    assert object_clouds(f, InstanceMasks.empty(*f.depth_m.shape), cfg) == []


def test_voxel_downsample_keeps_real_points():
    pts = np.random.default_rng(0).uniform(0, 0.05, (2000, 3))
    out, _, kept = voxel_downsample(pts, 0.01)
    np.testing.assert_array_equal(out, pts[kept])
    assert len(out) <= 125


def test_normals_orient_towards_viewpoint():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.1, 0.1, (500, 2)), np.zeros(500)]
    n = estimate_normals(pts, np.array([0, 0, -1.0]), 0.03, 30)
    assert np.all(n[:, 2] < -0.99)
