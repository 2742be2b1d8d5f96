"""The simulated RGB-D camera: PyBullet's renderer at the intrinsics of `CameraConfig`.

Poses are `T_world_camera` in the optical convention (+z forward, +x right, +y image-down).
Depth is in metres, 0 where nothing was hit. Noise models (config `camera.noise`):
    none      exact depth
    gaussian  independent N(0, gaussian_sigma) per pixel
    gamma     GIGA's (Dex-Net's) model: the whole image multiplied by one Gamma(k, 1/k) draw,
              then, with probability gp_rate, smooth correlated noise: N(0, gp_sigma) on a grid
              gp_scale times coarser than the image, upsampled bicubically (`gp_interpolation`
              "bicubic", Dex-Net's) or bilinearly ("bilinear": GIGA's `apply_dex_noise`, which
              zooms the grid with scipy's order-1 spline, corners on corners; used here as is).
    realsense, kinect   real depth cameras (mrgpd.sim.sensor_noise): range-dependent noise,
              axial quantisation, missing readings at edges, in baseline shadows and at grazing angles.
"""
from __future__ import annotations

import cv2
import numpy as np
import pybullet
from scipy import ndimage

from ..config import CameraConfig
from ..errors import InputError
from ..geometry import CameraIntrinsics, invert, look_at
from .sensor_noise import SENSOR_MODELS, apply_sensor_model

# Optical frame to OpenGL eye frame (x right, y up, z backwards).
_T_GL_OPTICAL = np.diag([1.0, -1.0, -1.0, 1.0])

#: the renderer's lighting arguments (pybullet.getCameraImage keywords) unless a Camera is given others
DEFAULT_LIGHT = {"shadow": 1, "lightDirection": [0.3, 0.5, 1.0]}


def intrinsics_from_config(cfg: CameraConfig) -> CameraIntrinsics:
    return CameraIntrinsics(cfg.width, cfg.height, cfg.fx, cfg.fy, cfg.cx, cfg.cy)


def projection_matrix(intr: CameraIntrinsics, near: float, far: float) -> list[float]:
    """OpenGL projection (column-major 16 floats) reproducing the pinhole model, row 0 = image top."""
    W, H = intr.width, intr.height
    P = np.array([
        [2 * intr.fx / W, 0.0, 1 - 2 * intr.cx / W, 0.0],
        [0.0, 2 * intr.fy / H, 2 * intr.cy / H - 1, 0.0],
        [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
        [0.0, 0.0, -1.0, 0.0],
    ])
    return P.T.reshape(-1).tolist()


def view_matrix(T_world_camera: np.ndarray) -> list[float]:
    """OpenGL view matrix (column-major 16 floats) of an optical-frame camera pose."""
    return (_T_GL_OPTICAL @ invert(np.asarray(T_world_camera))).T.reshape(-1).tolist()


def side_view_pose(polar_deg: float, azimuth_deg: float, distance: float,
                   target: np.ndarray = (0.0, 0.0, 0.0)) -> np.ndarray:
    """T_world_camera (4,4) on a sphere around `target`: `polar_deg` from vertical, looking at it."""
    th, ph = np.deg2rad(polar_deg), np.deg2rad(azimuth_deg)
    target = np.asarray(target, dtype=np.float64)
    eye = target + distance * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
    return look_at(eye, target, up=(0.0, 0.0, 1.0))


def apply_depth_noise(depth_m: np.ndarray, cfg: CameraConfig, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """The noise model `cfg.noise` applied to an (H,W) float32 depth image; 0 (no reading) stays 0.

    Returns (noisy depth (H,W) float32 metres, the whole-image scale drawn: 1.0 unless "gamma")."""
    valid = depth_m > 0
    if cfg.noise == "none":
        return depth_m, 1.0
    if cfg.noise in SENSOR_MODELS:  # real-camera models (mrgpd.sim.sensor_noise)
        return apply_sensor_model(depth_m, cfg, rng), 1.0
    scale = 1.0
    if cfg.noise == "gaussian":
        out = depth_m + rng.normal(0.0, cfg.gaussian_sigma, depth_m.shape).astype(np.float32)
    elif cfg.noise == "gamma":
        if cfg.gp_interpolation not in ("bicubic", "bilinear"):
            raise InputError(f"camera.gp_interpolation: expected bicubic|bilinear, got {cfg.gp_interpolation!r}")
        scale = float(np.float32(rng.gamma(cfg.gamma_shape, 1.0 / cfg.gamma_shape)))
        out = depth_m * np.float32(scale)
        if rng.random() < cfg.gp_rate:
            H, W = depth_m.shape
            h, w = max(1, int(H / cfg.gp_scale)), max(1, int(W / cfg.gp_scale))
            coarse = rng.normal(0.0, cfg.gp_sigma, (h, w)).astype(np.float32)
            if cfg.gp_interpolation == "bicubic":
                out = out + cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC)
            else:
                out = out + ndimage.zoom(coarse, (H / h, W / w), order=1)
    else:
        raise InputError(f"camera.noise: expected none|gaussian|gamma|{'|'.join(SENSOR_MODELS)}, got {cfg.noise!r}")
    return np.where(valid & (out > 0), out, 0.0).astype(np.float32), scale


class Camera:
    """Renders colour (H,W,3) uint8, depth (H,W) float32 metres and PyBullet's body-id mask (H,W) int32."""

    def __init__(self, cfg: CameraConfig, light: dict | None = None) -> None:
        self.cfg = cfg
        # getCameraImage lighting keywords (lightDirection, lightColor, lightAmbientCoeff, ...);
        # mrgpd.sim.randomize draws them per scene.
        self.light = dict(DEFAULT_LIGHT) if light is None else dict(light)
        self.intrinsics = intrinsics_from_config(cfg)
        self._proj = projection_matrix(self.intrinsics, cfg.near, cfg.far)

    def render(self, client, T_world_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact (noise-free) images of the scene in `client` seen from `T_world_camera`."""
        W, H = self.intrinsics.width, self.intrinsics.height
        _, _, rgba, zbuf, seg = client.getCameraImage(
            W, H, viewMatrix=view_matrix(T_world_camera), projectionMatrix=self._proj,
            renderer=pybullet.ER_TINY_RENDERER, **self.light)
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)
        zbuf = np.asarray(zbuf, dtype=np.float32).reshape(H, W)
        seg = np.asarray(seg, dtype=np.int32).reshape(H, W)
        n, f = self.cfg.near, self.cfg.far
        depth = (f * n / (f - (f - n) * zbuf)).astype(np.float32)
        depth[(zbuf >= 1.0) | (seg < 0)] = 0.0  # nothing hit
        return np.ascontiguousarray(rgba[..., :3]), depth, seg
