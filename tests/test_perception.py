import numpy as np
import open3d as o3d
import pytest

from mrgpd.config import PerceptionConfig
from mrgpd.geometry import CameraIntrinsics, fit_plane_ransac, look_at, voxel_downsample, voxel_keys
from mrgpd.perception import estimate_normals, object_clouds, scene_cloud, smallest_eigenvectors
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


@pytest.mark.parametrize("scale", [1.0, 1e7])  # 1e7 m: too wide for one int64 key, rows ranked instead
def test_voxel_keys_group_and_order_voxels_as_their_index_rows_do(scale):
    pts = np.random.default_rng(3).uniform(-0.015, 0.015, (5000, 3)) * scale
    rows = np.floor(pts / 0.003).astype(np.int64)
    _, first_rows, inverse_rows = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    _, first_keys, inverse_keys = np.unique(voxel_keys(pts, 0.003), return_index=True, return_inverse=True)
    np.testing.assert_array_equal(first_keys, first_rows)   # the same first point of each voxel
    np.testing.assert_array_equal(inverse_keys, inverse_rows.reshape(-1))   # in the same order
    assert len(first_keys) < len(pts) / 2 or scale > 1   # at 3 mm most voxels hold several points


def test_normals_orient_towards_viewpoint():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-0.1, 0.1, (500, 2)), np.zeros(500)]
    n = estimate_normals(pts, np.array([0, 0, -1.0]), 0.03, 30)
    assert np.all(n[:, 2] < -0.99)


def sphere_and_plane(rng):
    """A 5 cm sphere centred 0.5 m in front of the origin and a plane patch behind it, with 0.3 mm noise."""
    d = rng.normal(size=(3000, 3))
    sphere = 0.05 * d / np.linalg.norm(d, axis=1, keepdims=True) + [0.0, 0.0, 0.5]
    plane = np.c_[rng.uniform(-0.15, 0.15, (3000, 2)), np.full(3000, 0.6)]
    pts = np.vstack([sphere, plane])
    return pts + rng.normal(scale=0.0003, size=pts.shape), len(sphere)


def test_normals_match_open3d_up_to_sign_on_sphere_and_plane():
    pts, n_sphere = sphere_and_plane(np.random.default_rng(0))
    ours = estimate_normals(pts, np.zeros(3), 0.015, 30)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.015, max_nn=30))
    dot = np.abs(np.einsum("ij,ij->i", ours, np.asarray(pcd.normals)))
    assert np.all(dot > 0.9999)
    np.testing.assert_allclose(np.linalg.norm(ours, axis=1), 1.0, atol=1e-9)
    # Oriented towards the viewpoint (the origin): the visible hemisphere and the plane face -z.
    assert np.all(np.einsum("ij,ij->i", ours, -pts) > 0)
    radial = (pts[:n_sphere] - [0.0, 0.0, 0.5]) / 0.05
    assert np.median(np.abs(np.einsum("ij,ij->i", ours[:n_sphere], radial))) > 0.999


def test_normals_outward_from_centroid_and_isolated_points():
    pts, n_sphere = sphere_and_plane(np.random.default_rng(1))
    sphere = pts[:n_sphere]
    n = estimate_normals(sphere, np.zeros(3), 0.015, 30, outward_from_centroid=True)
    assert np.all(np.einsum("ij,ij->i", n, sphere - sphere.mean(axis=0)) > 0)
    # Points with fewer than 3 neighbours within the radius face the viewpoint.
    lonely = np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0], [0.3, 0.001, 1.0]])
    n = estimate_normals(lonely, np.array([0.0, 0.0, 0.0]), 0.015, 30)
    np.testing.assert_allclose(n, -lonely / np.linalg.norm(lonely, axis=1, keepdims=True), atol=1e-12)
    assert estimate_normals(np.zeros((0, 3)), np.zeros(3), 0.015, 30).shape == (0, 3)


def test_smallest_eigenvectors_match_eigh_including_degenerate_matrices():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(2000, 3, 3)) * rng.uniform(1e-4, 1.0, (2000, 1, 1))
    cov = np.einsum("nij,nkj->nik", a, a)
    cov[0] = np.diag([1.0, 1.0, 1.0])          # all three equal
    cov[1] = np.diag([2.0, 1e-9, 1e-9])        # two equal smallest (a line)
    cov[2] = 0.0
    cov[3] = np.diag([3.0, 2.0, 1e-12])        # a perfect plane
    v = smallest_eigenvectors(cov)
    w, V = np.linalg.eigh(cov)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-9)
    # v is an eigenvector of the smallest eigenvalue: C v = w0 v (up to the spread of eigenvalues).
    residual = np.linalg.norm(np.einsum("nij,nj->ni", cov, v) - w[:, :1] * v, axis=1)
    assert np.all(residual <= 1e-7 * np.maximum(w[:, 2], 1e-300))
    np.testing.assert_allclose(np.abs(v[3]), [0, 0, 1], atol=1e-12)


def test_ransac_finds_a_known_plane_among_outliers():
    rng = np.random.default_rng(3)
    normal = np.array([0.2, -0.3, 0.9])
    normal /= np.linalg.norm(normal)
    u = np.cross(normal, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    st = rng.uniform(-0.3, 0.3, (3000, 2))
    plane_pts = st[:, :1] * u + st[:, 1:] * v + 0.4 * normal + rng.normal(scale=0.001, size=(3000, 1)) * normal
    outliers = rng.uniform(-0.3, 0.3, (2000, 3)) + 0.4 * normal + 0.1 * normal
    pts = np.vstack([plane_pts, outliers])
    plane, inliers = fit_plane_ransac(pts, 0.005, np.random.default_rng(0), up=normal)
    assert plane @ np.r_[normal, 0] > 0.9999                       # along `up`
    assert abs(plane[3] + 0.4) < 1e-3                            # n.p + d = 0 at 0.4 m along n
    assert inliers[:3000].mean() > 0.99 and inliers[3000:].mean() < 0.05
    # Reproducible from the seed; a subset scoring gives the same plane; tilt limits are honoured.
    again, _ = fit_plane_ransac(pts, 0.005, np.random.default_rng(0), up=normal)
    np.testing.assert_array_equal(plane, again)
    sub, _ = fit_plane_ransac(pts, 0.005, np.random.default_rng(0), eval_points=500)
    assert abs(abs(sub[:3] @ normal) - 1) < 1e-4
    assert fit_plane_ransac(pts, 0.005, np.random.default_rng(0), up=u, max_tilt_deg=5.0)[0][:3] @ normal < 0.5
    assert fit_plane_ransac(pts[:2], 0.005, np.random.default_rng(0)) is None
    line = np.c_[np.linspace(0, 1, 50), np.zeros(50), np.zeros(50)]
    assert fit_plane_ransac(line, 0.005, np.random.default_rng(0)) is None   # collinear: no plane


def test_default_crop_keeps_a_table_seen_low_through_a_depth_scale_error():
    # The benchmark's Gamma noise scales depth by a few per cent: 5 % deeper puts this table
    # 2.5 cm low. The planner checks every hand against that table, so the crop must keep it.
    f = table_frame()
    scaled = RGBDFrame(f.color, f.depth_m * np.float32(1.05), f.intrinsics, f.T_world_camera, f.instances)
    floor = PerceptionConfig().workspace_min[2]  # the default crop's floor; x, y opened wide
    cfg = PerceptionConfig(voxel_size=0.0, workspace_min=[-1.0, -1.0, floor], workspace_max=[1.0, 1.0, 0.3])
    exact, low = scene_cloud(f, cfg), scene_cloud(scaled, cfg)
    assert len(low) == len(exact)
    np.testing.assert_allclose(np.median(low.points[:, 2]), -0.025, atol=1e-3)
