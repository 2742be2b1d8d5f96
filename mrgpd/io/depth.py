"""Depth images: 16-bit PNG in depth units, float .npy/.exr in metres; readings beyond
MAX_RANGE_M or non-finite are no reading (NaN)."""
from __future__ import annotations

import os
from io import BytesIO
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from .files import _default_max_pixels, check_file, read_bytes_limited
from .images import _read_image


# m: no depth camera measures farther; a depth beyond is no reading (a sensor's "no return" code, or
# corrupt data), and a cloud point beyond an error. Bounded values keep squares finite in float32.
MAX_RANGE_M = 1000.0


def decode_depth(depth_raw: np.ndarray, depth_scale: float, source: str) -> np.ndarray:
    """A 16-bit depth image (depth_scale units per metre), or a float one in metres, to metres
    (float32), validating its unit and content. Float NaN, inf and negative values, and values
    beyond MAX_RANGE_M, are no reading (0)."""
    if depth_raw.dtype in (np.float32, np.float64):
        return decode_float_depth(depth_raw, source)
    if depth_raw.dtype != np.uint16:
        raise InputError(f"{source}: depth must be a 16-bit PNG (depth_scale units per metre), got {depth_raw.dtype}")
    if depth_raw.ndim != 2:
        raise InputError(f"{source}: depth must be single-channel, got shape {depth_raw.shape}")
    if not np.any(depth_raw):
        raise InputError(f"{source}: depth image is all zeros (no readings)")
    depth_m = depth_raw.astype(np.float32) / np.float32(depth_scale)
    depth_m[~(depth_m <= MAX_RANGE_M)] = 0.0  # as decode_float_depth: beyond any camera's range is no reading
    valid = depth_m[depth_m > 0]
    median = float(np.median(valid))
    # A tabletop camera sees things between a few cm and a few metres; outside that
    # the depth_scale is almost certainly wrong (e.g. metres stored with scale 1000).
    if not (0.05 <= median <= 10.0):
        raise InputError(f"{source}: median depth {median:.4g} m with depth_scale {depth_scale:g} is implausible; "
                         "is depth_scale (units per metre) right?")
    return depth_m


def decode_float_depth(depth: np.ndarray, source: str) -> np.ndarray:
    """A float depth image (H,W) or (H,W,1) in metres to float32 metres, 0 = no reading (NaN, inf,
    values <= 0 or beyond MAX_RANGE_M)."""
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise InputError(f"{source}: depth must be single-channel, got shape {depth.shape}")
    with np.errstate(over="ignore"):  # float64 past float32's range turns inf: no reading, as below
        depth_m = np.asarray(depth, dtype=np.float32)
    depth_m = np.where((depth_m > 0) & (depth_m <= MAX_RANGE_M), depth_m, np.float32(0.0)).astype(np.float32)
    if not np.any(depth_m):
        raise InputError(f"{source}: depth image has no valid readings")
    median = float(np.median(depth_m[depth_m > 0]))
    if not (0.05 <= median <= 10.0):
        raise InputError(f"{source}: median depth {median:.4g} is implausible for metres; float depth must be in metres")
    return depth_m


DEPTH_NAMES = ("depth.png", "depth.npy", "depth.exr")


def read_depth_file(path: str | Path, max_pixels: int | None = None) -> np.ndarray:
    """The raw depth array of a depth file: .png (16-bit, depth_scale units), .npy (float metres,
    or uint16 in depth_scale units; never pickles) or .exr (float metres, through OpenCV's
    OpenEXR codec). Decode it with `decode_depth`. At most `max_pixels` pixels (default
    runtime.max_image_pixels): a .png by its header, a .npy or .exr by its size on disk, both
    before decoding."""
    p = Path(path)
    suffix = p.suffix.lower()
    max_pixels = _default_max_pixels() if max_pixels is None else max_pixels
    if suffix in (".npy", ".exr"):
        st = check_file(p, "depth file")
        if st.st_size > 8 * max_pixels + (1 << 16):
            raise InputError(f"{p}: {st.st_size} bytes is more than a depth image of {max_pixels} pixels "
                             "(runtime.max_image_pixels)")
        data = read_bytes_limited(p, 8 * max_pixels + (1 << 16), "depth file")
    if suffix == ".npy":
        try:
            a = np.load(BytesIO(data), allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise InputError(f"{p}: not a readable .npy array ({e})") from None
        if not isinstance(a, np.ndarray) or a.dtype not in (np.float32, np.float64, np.uint16):
            raise InputError(f"{p}: expected a float32/float64 (metres) or uint16 depth array, got "
                             f"{getattr(a, 'dtype', type(a))}")
        return a
    if suffix == ".exr":
        os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
        try:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
        except cv2.error:
            img = None
        if img is None:
            raise InputError(f"{p}: this OpenCV cannot read the .exr (OpenEXR codec off or the file unreadable); "
                             "give depth as a 16-bit .png or a float .npy in metres")
        if img.ndim == 3:
            img = img[:, :, -1] if img.shape[2] != 3 else img[:, :, 0]  # a depth channel, written grey
        return img
    if suffix == ".png":
        return _read_image(p, cv2.IMREAD_UNCHANGED, max_pixels)
    raise InputError(f"{p}: depth must be .png (16-bit), .npy or .exr (float metres)")
