"""The geometric segmenter's DBSCAN (ours, vectorised) against known geometry and Open3D's."""
from pathlib import Path

import numpy as np
import pytest

from mrgpd import io
from mrgpd.geometry import voxel_centroids
from mrgpd.perception import depth_to_points
from mrgpd.segmentation.geometric import dbscan

SCENE = Path(__file__).resolve().parent / "fixtures" / "scene_packed"


def test_two_lines_a_border_point_and_noise():
    """Two rows of points 5 mm apart, 3 cm between the rows' ends, one point beside each row's
    end (within eps of one point only: not core, but a border point), one far away (noise)."""
    row_a = np.c_[np.arange(6) * 0.005, np.zeros(6), np.zeros(6)]
    row_b = row_a + [0.055, 0.0, 0.0]
    border_b = [[0.085, 0.0, 0.0]]       # 5 mm past row b's last point
    border_a = [[-0.005, 0.0, 0.0]]      # 5 mm before row a's first
    far = [[0.0, 0.5, 0.0]]
    points = np.concatenate([row_b, border_b, far, row_a, border_a])
    labels = dbscan(points, eps=0.0055, min_points=3)
    # Clusters numbered by their lowest point index: row b (index 0..5) first.
    np.testing.assert_array_equal(labels, [0] * 6 + [0, -1] + [1] * 6 + [1])
    assert (dbscan(points, eps=0.0055, min_points=4) == -1).all()  # the rows' ends hold 2 neighbours and themselves
    assert dbscan(np.zeros((0, 3)), 0.01, 5).shape == (0,)
    np.testing.assert_array_equal(dbscan(points[:1], 0.01, 1), [0])  # one point is its own core


def test_a_border_point_between_two_clusters_joins_the_first():
    """A point within eps of a core point of each of two clusters, core in neither: it takes the
    lower-numbered cluster, as Open3D's scan (which reaches it from that cluster first) does."""
    a = np.c_[np.zeros(5), np.arange(5) * 0.004, np.zeros(5)]           # a vertical row at x = 0
    b = a + [0.018, 0.0, 0.0]                                           # another at x = 18 mm
    middle = [[0.009, 0.0, 0.0]]                                        # 9 mm from each row's first point
    labels = dbscan(np.concatenate([middle, b, a]), eps=0.0095, min_points=4)
    assert labels[0] == 0 and (labels[1:6] == 0).all() and (labels[6:] == 1).all()


def test_the_labels_are_open3ds():
    """The same labels as Open3D's cluster_dbscan on random blobs with noise, every parameter drawn,
    and on the voxel centroids of a shipped scene's whole cloud."""
    o3d = pytest.importorskip("open3d")

    def reference(p, eps, min_points):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        return np.asarray(cloud.cluster_dbscan(eps=eps, min_points=min_points), np.int64)

    rng = np.random.default_rng(0)
    for _ in range(60):
        blobs = [rng.normal(rng.uniform(-0.1, 0.1, 3), rng.uniform(0.003, 0.02), (rng.integers(5, 200), 3))
                 for _ in range(rng.integers(1, 6))]
        p = np.concatenate(blobs + [rng.uniform(-0.15, 0.15, (rng.integers(0, 40), 3))])
        eps, min_points = float(rng.uniform(0.004, 0.02)), int(rng.integers(1, 12))
        np.testing.assert_array_equal(dbscan(p, eps, min_points), reference(p, eps, min_points))
    points, _ = depth_to_points(io.read_scene(SCENE))
    centroids, _ = voxel_centroids(points[np.all(np.isfinite(points), axis=1)], 0.003)
    labels = dbscan(centroids, 0.01, 5)
    assert labels.max() >= 1
    np.testing.assert_array_equal(labels, reference(centroids, 0.01, 5))
