import numpy as np
import pytest

from mrgpd.errors import InputError
from mrgpd.geometry import (CameraIntrinsics, axis_angle_to_matrix, backed_off, deproject, invert, is_rigid, look_at,
                            make_transform, matrix_to_quat_xyzw, project, quat_xyzw_to_matrix, transform_points)


def random_transforms(rng, n):
    axes = rng.normal(size=(n, 3))
    R = axis_angle_to_matrix(axes, rng.uniform(-np.pi, np.pi, n))
    return make_transform(R, rng.normal(size=(n, 3)))


def test_invert_round_trip_batched():
    T = random_transforms(np.random.default_rng(0), 20)
    np.testing.assert_allclose(invert(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    assert all(is_rigid(t) for t in T)


def test_quaternion_round_trip_including_180_degree_turns():
    rng = np.random.default_rng(1)
    R = np.concatenate([random_transforms(rng, 50)[:, :3, :3],
                        axis_angle_to_matrix(np.eye(3), np.full(3, np.pi))])
    q = matrix_to_quat_xyzw(R)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat_xyzw_to_matrix(q), R, atol=1e-9)


def test_quaternion_known_value():
    R = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), np.pi / 2)
    np.testing.assert_allclose(matrix_to_quat_xyzw(R), [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)


def test_is_rigid_rejects_scaled_and_reflected():
    T = np.eye(4)
    T[0, 0] = 2
    assert not is_rigid(T)
    T = np.eye(4)
    T[2, 2] = -1
    assert not is_rigid(T)
    assert not is_rigid(np.full((4, 4), np.nan))


def test_deproject_matches_hand_computed_pixel():
    intr = CameraIntrinsics(640, 480, 500.0, 510.0, 320.0, 240.0)
    depth = np.zeros((480, 640), np.float32)
    depth[100, 400] = 0.8  # v=100, u=400
    depth[5, 5] = np.nan
    points, pixel_index = deproject(depth, intr)
    assert points.shape == (1, 3)
    # x = (u - cx) z / fx, y = (v - cy) z / fy
    np.testing.assert_allclose(points[0], [(400 - 320) * 0.8 / 500, (100 - 240) * 0.8 / 510, 0.8], rtol=1e-6)
    assert pixel_index[0] == 100 * 640 + 400
    np.testing.assert_allclose(project(points, intr), [[400, 100]], atol=1e-6)


def test_intrinsics_dict_round_trip_and_errors():
    intr = CameraIntrinsics(640, 480, 540.0, 540.0, 320.0, 240.0)
    assert CameraIntrinsics.from_dict(intr.to_dict()) == intr
    assert CameraIntrinsics.from_K(intr.K, 640, 480) == intr
    with pytest.raises(InputError, match="fx"):
        CameraIntrinsics.from_dict({**intr.to_dict(), "fx": -1})
    with pytest.raises(InputError, match="cx"):
        CameraIntrinsics.from_dict({**intr.to_dict(), "cx": 900})


def test_look_at_points_optical_axis_at_target():
    T = look_at([0.3, 0.0, 0.5], [0.0, 0.0, 0.0])
    assert is_rigid(T)
    target_camera = transform_points(invert(T), np.zeros((1, 3)))[0]
    np.testing.assert_allclose(target_camera[:2], 0, atol=1e-12)
    assert target_camera[2] > 0


def test_backed_off_moves_each_pose_back_along_its_own_z():
    """A grasp approaching along world -z (pointing down) backed off 5 cm starts 5 cm higher; a
    tilted one moves along its own tilted axis; the rotation is kept."""
    down = make_transform(np.diag([1.0, -1.0, -1.0]), [0.1, 0.2, 0.3])
    tilted = make_transform(axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), np.pi / 2), [0.0, 0.0, 0.0])   # z axis -> -y
    out = backed_off(np.stack([down, tilted]), 0.05)
    assert np.allclose(out[0, :3, 3], [0.1, 0.2, 0.35]) and np.allclose(out[1, :3, 3], [0.0, 0.05, 0.0])
    assert np.allclose(out[:, :3, :3], np.stack([down, tilted])[:, :3, :3])
    assert np.allclose(backed_off(down, 0.0), down) and backed_off(down, 0.05) is not down
