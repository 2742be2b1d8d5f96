"""Real depth cameras for the simulator: `camera.noise=realsense` or `camera.noise=kinect`.

Both are triangulating sensors (active stereo, structured light) with a horizontal baseline b
between the camera and its second view (second imager or projector), so their errors live in
disparity d = f b / z (pixels):
- range noise: Gaussian disparity noise of `disparity_sigma` px, that is a depth error of
  z^2 / (f b) * disparity_sigma, growing with the square of the range (a few mm at 0.6 m);
- axial quantisation: disparity in steps of 1 / `subpixel` px, so depth in steps that grow
  as z^2 (the terraces real depth images show on tilted tables);
- missing readings where the second view cannot see the point: the shadow a depth edge
  casts along the baseline (a pixel is hidden when a pixel k columns to its left is nearer by
  more than k px of disparity), and, with probability rising from `grazing_start_deg` to
  `grazing_end_deg`, on surfaces seen at grazing incidence; and at depth edges, where the
  matching window straddles the edge (`edge_drop` of the pixels next to a jump of more than
  `edge_jump` m).
The GIGA model (`camera.noise=gamma`, mrgpd.sim.camera) stays the benchmark's default.

Camera placements like the real frames of ../shared/real (with `--set`): overhead
(camera.polar_deg=8 camera.distance=0.75), oblique (camera.polar_deg=35 camera.distance=0.9),
far (camera.polar_deg=30 camera.distance=1.2); see PLACEMENTS.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import CameraConfig


@dataclass(frozen=True)
class SensorModel:
    baseline: float            # m, camera to projector / second imager
    disparity_sigma: float     # px, 1-sigma disparity noise
    subpixel: int              # disparity steps per pixel
    depth_unit: float          # m, the depth stream's unit (16-bit output)
    grazing_start_deg: float   # incidence angle where readings start to go missing
    grazing_end_deg: float     # ... and where none are left
    edge_jump: float           # m, a neighbour this much farther or nearer is a depth edge
    edge_drop: float           # probability that a pixel at a depth edge has no reading


SENSOR_MODELS = {
    # Intel RealSense D435 (active stereo, 50 mm baseline, 1/32 px subpixel steps, depth in mm).
    "realsense": SensorModel(0.050, 0.15, 32, 0.001, 70.0, 85.0, 0.02, 0.5),
    # Microsoft Kinect v1 / Primesense (structured light, 75 mm baseline, 1/8 px steps).
    "kinect": SensorModel(0.075, 0.15, 8, 0.001, 65.0, 82.0, 0.02, 0.7),
}

PLACEMENTS = {  # camera.polar_deg (from vertical), camera.distance (m to the workspace centre)
    "overhead": (8.0, 0.75),
    "oblique": (35.0, 0.9),
    "far": (30.0, 1.2),
}


def range_sigma(z: np.ndarray | float, model: SensorModel, fx: float) -> np.ndarray:
    """1-sigma depth noise (m) at range z (m): z^2 / (f b) * disparity_sigma."""
    z = np.asarray(z, dtype=np.float64)
    return z * z / (fx * model.baseline) * model.disparity_sigma


def _baseline_shadow(disp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(H,W) True where a nearer pixel k columns to the left hides the point from the second view
    (its disparity exceeds this one's by more than k)."""
    H, W = disp.shape
    d = np.where(valid, disp, -np.inf)
    hidden = np.zeros((H, W), bool)
    span = int(min(W - 1, np.ceil(np.nanmax(np.where(valid, disp, 0)) - np.nanmin(np.where(valid, disp, np.inf)))))
    for k in range(1, max(span, 0) + 1):
        hidden[:, k:] |= d[:, :-k] > d[:, k:] + k
    return hidden & valid


def _incidence_cos(depth: np.ndarray, cfg: CameraConfig) -> np.ndarray:
    """(H,W) |cos| of the angle between each pixel's ray and its surface normal (from depth differences)."""
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([(u - cfg.cx) / cfg.fx, (v - cfg.cy) / cfg.fy, np.ones_like(u)], axis=-1)
    p = rays * depth[..., None]
    du = np.zeros_like(p)
    dv = np.zeros_like(p)
    du[:, 1:-1] = p[:, 2:] - p[:, :-2]
    dv[1:-1] = p[2:] - p[:-2]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1) * np.linalg.norm(rays, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.abs(np.einsum("hwi,hwi->hw", n, rays)) / norm
    return np.where(np.isfinite(c), c, 1.0)


def apply_sensor_model(depth_m: np.ndarray, cfg: CameraConfig, rng: np.random.Generator) -> np.ndarray:
    """The sensor `cfg.noise` names (SENSOR_MODELS) applied to an exact (H,W) float32 depth image
    in metres (0 = no reading); returns the measured depth, 0 where the sensor gives none."""
    model = SENSOR_MODELS[cfg.noise]
    depth = np.asarray(depth_m, dtype=np.float64)
    valid = depth > 0
    fb = cfg.fx * model.baseline
    disp = np.where(valid, fb / np.where(valid, depth, 1.0), 0.0)
    missing = _baseline_shadow(disp, valid)
    # Grazing incidence: readings fade out between the two angles.
    cos = _incidence_cos(np.where(valid, depth, np.nan), cfg)
    angle = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
    p_graze = np.clip((angle - model.grazing_start_deg) / (model.grazing_end_deg - model.grazing_start_deg), 0, 1)
    missing |= valid & (rng.random(depth.shape) < p_graze)
    # Depth edges: a neighbour (4-connected) farther or nearer by more than edge_jump, or missing.
    padded = np.pad(np.where(valid, depth, 0.0), 1, mode="edge")
    edge = np.zeros(depth.shape, bool)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb = padded[1 + dy:1 + dy + depth.shape[0], 1 + dx:1 + dx + depth.shape[1]]
        edge |= (nb == 0) | (np.abs(nb - depth) > model.edge_jump)
    missing |= valid & edge & (rng.random(depth.shape) < model.edge_drop)
    # Range noise and quantisation in disparity.
    noisy = disp + rng.normal(0.0, model.disparity_sigma, depth.shape)
    noisy = np.round(noisy * model.subpixel) / model.subpixel
    ok = valid & ~missing & (noisy > 0)
    out = np.where(ok, fb / np.where(ok, noisy, 1.0), 0.0)
    out = np.round(out / model.depth_unit) * model.depth_unit
    return np.where(ok & (out > 0), out, 0.0).astype(np.float32)
