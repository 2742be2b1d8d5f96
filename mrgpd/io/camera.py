"""Camera files: intrinsics (ours, Open3D's PinholeCameraIntrinsic JSON, a 3x3 K), camera.json's
T_world_camera and stated table height, each checked for sense."""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..geometry import CameraIntrinsics, finite_number, rigid_transform


def _matrix(value, where: str) -> np.ndarray:
    return rigid_transform(value, where)


# Focal lengths (px) within these multiples of the image's larger side: 0.05 is a 170-degree view,
# 100 a 0.6-degree one; outside, the file's numbers are in another unit or corrupt.
FOCAL_RANGE = (0.05, 100.0)


def check_intrinsics_sense(intr: CameraIntrinsics, source: str) -> None:
    """A one-line InputError naming `source` for focal lengths no camera has (1e300, 1e-300 px)."""
    size = max(intr.width, intr.height)
    for key in ("fx", "fy"):
        f = getattr(intr, key)
        if not FOCAL_RANGE[0] * size <= f <= FOCAL_RANGE[1] * size:
            raise InputError(f"{source}: field '{key}' {f:g} px is implausible for a {intr.width}x{intr.height} "
                             f"image (expected {FOCAL_RANGE[0]:g} to {FOCAL_RANGE[1]:g} times {size} px)")


def parse_camera(d: dict, source: str) -> tuple[CameraIntrinsics, float, np.ndarray | None]:
    """camera.json content to (intrinsics, depth_scale, T_world_camera); errors name `source` and the field.
    T_world_camera is None where camera.json has none (the world is then made from the support plane)."""
    if not isinstance(d, dict):
        raise InputError(f"{source}: expected a JSON object")
    intr = CameraIntrinsics.from_dict(d, source)
    check_intrinsics_sense(intr, source)
    if "depth_scale" not in d:
        raise InputError(f"{source}: missing field 'depth_scale'")
    depth_scale = finite_number(d["depth_scale"], f"{source}: field 'depth_scale'", positive=True)
    if "T_world_camera" not in d:
        return intr, depth_scale, None
    T = _matrix(d["T_world_camera"], f"{source}: field 'T_world_camera'")
    return intr, depth_scale, T


def parse_table_height(d: dict, source: str, has_extrinsics: bool) -> float | None:
    """camera.json's optional `table_height` (world z of the table top, m), or None. It needs
    T_world_camera: the world it is a height in."""
    if d.get("table_height") is None:
        return None
    if not has_extrinsics:
        raise InputError(f"{source}: field 'table_height' needs 'T_world_camera' (the world frame it is a height in)")
    height = finite_number(d["table_height"], f"{source}: field 'table_height'")
    if abs(height) > 10.0:
        raise InputError(f"{source}: field 'table_height' {height:g} m is no tabletop's height (|z| <= 10 m)")
    return height


def parse_intrinsics(d, source: str, depth_scale: float | None = None) -> dict:
    """An intrinsics file's content as camera.json content (width, height, fx, fy, cx, cy,
    depth_scale, T_world_camera where given). Accepted: our camera.json; Open3D's
    PinholeCameraIntrinsic JSON ({"width", "height", "intrinsic_matrix": 9 numbers,
    column-major}); the RealSense style {"fx", "fy", "ppx", "ppy", "width", "height"} (its
    optional "depth_scale" is metres per unit, as librealsense reports it). `depth_scale`
    (units per metre) overrides the file's; without either, 1000 (millimetres)."""
    if not isinstance(d, dict):
        raise InputError(f"{source}: expected a JSON object")
    if "intrinsic_matrix" in d:
        m = d["intrinsic_matrix"]
        # 9 numbers, flat as Open3D writes them or 3 rows of 3; numpy would take "540" or true for one
        flat = [v for row in m for v in (row if isinstance(row, (list, tuple)) else [row])] \
            if isinstance(m, (list, tuple)) else None
        if flat is None or len(flat) != 9 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in flat):
            raise InputError(f"{source}: field 'intrinsic_matrix' must hold 9 finite numbers (3x3, column-major)")
        K = np.asarray(flat, dtype=np.float64).reshape(3, 3).T  # Open3D writes it column-major
        check_camera_matrix(K, f"{source}: field 'intrinsic_matrix'")
        out = {"width": d.get("width"), "height": d.get("height"), "fx": K[0, 0], "fy": K[1, 1],
               "cx": K[0, 2], "cy": K[1, 2]}
    elif "ppx" in d or "ppy" in d:
        out = {"width": d.get("width"), "height": d.get("height"), "fx": d.get("fx"), "fy": d.get("fy"),
               "cx": d.get("ppx"), "cy": d.get("ppy")}
        if "depth_scale" in d:
            mpu = finite_number(d["depth_scale"], f"{source}: field 'depth_scale'", positive=True)
            out["depth_scale"] = 1.0 / mpu
    elif "fx" in d and "cx" in d:
        out = dict(d)
    else:
        raise InputError(f"{source}: not a camera.json, an Open3D PinholeCameraIntrinsic JSON (intrinsic_matrix) "
                         "or a RealSense-style intrinsics JSON (fx, fy, ppx, ppy)")
    for key in ("width", "height"):
        if out.get(key) is None:
            raise InputError(f"{source}: missing field '{key}'")
    if depth_scale is not None:
        out["depth_scale"] = float(depth_scale)
    out.setdefault("depth_scale", 1000.0)
    parse_camera(out, source)  # every field checked now, whichever style the file was in
    return out


# The largest skew |K[0,1]| / fx taken as none: CameraIntrinsics has no skew, and this much moves a
# point at the edge of a 1000-px-high image by under half a pixel.
MAX_SKEW = 1e-3


def check_camera_matrix(K: np.ndarray, where: str) -> None:
    """A pinhole camera matrix: zeros below the diagonal, K[2,2] = 1 and a negligible skew (one
    line naming `where` otherwise; a row-major matrix read column-major fails here)."""
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or abs(K[2, 2] - 1.0) > 1e-9:
        raise InputError(f"{where}: not a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (column-major); "
                         f"rows {K[1].tolist()} and {K[2].tolist()}")
    if abs(K[0, 1]) > MAX_SKEW * abs(K[0, 0]):
        raise InputError(f"{where}: skew {K[0, 1]:g} is more than {MAX_SKEW:g} of fx {K[0, 0]:g}; "
                         "skewed cameras are not supported")
