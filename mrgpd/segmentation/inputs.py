"""What the segmentation network sees: colour, depth, or both (`segmentation.input`).

- ``rgb``: the colour image, (3,H,W) in [0,1] (the shipped weights);
- ``depth``: a normalised depth image (1 channel) and, with `depth_normals`, the surface
  normals computed from it (3 channels), in place of the colour: depth-only networks
  trained on synthetic depth carry over to real sensors far better than colour ones;
- ``rgbd``: colour then the depth channels; only the first convolution is wider.

Depth channel: 0.5 at the median valid depth of the image, rising towards the camera
by 1 per `2 * depth_range` metres, clipped to [0,1]; no reading is 0 (it reads as far).
Relative to the median, so a camera 0.4 m or 1.2 m from the table gives the same range of values.
Normal channels: the unit normal in the camera frame (pointing at the camera) as 0.5 + 0.5 n;
pixels without a normal (no reading, or a depth edge) are 0.5 (the zero vector).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError

INPUT_MODES = ("rgb", "depth", "rgbd")
#: torchvision's defaults (what the shipped rgb network was trained with) and ours for depth channels
RGB_MEAN, RGB_STD = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]
DEPTH_MEAN, DEPTH_STD = 0.5, 0.25
#: a neighbour farther than this fraction of the depth is across an edge (no normal there)
EDGE_FRACTION = 0.03


def check_mode(mode: str) -> str:
    if mode not in INPUT_MODES:
        raise InputError(f"segmentation.input: expected one of {', '.join(INPUT_MODES)}, got {mode!r}")
    return mode


def channel_names(mode: str, normals: bool) -> list[str]:
    """The input channels in order, e.g. ['r', 'g', 'b', 'depth', 'nx', 'ny', 'nz'] for rgbd with normals."""
    check_mode(mode)
    names = ["r", "g", "b"] if mode in ("rgb", "rgbd") else []
    if mode in ("depth", "rgbd"):
        names += ["depth"] + (["nx", "ny", "nz"] if normals else [])
    return names


def mean_std(mode: str, normals: bool) -> tuple[list[float], list[float]] | tuple[None, None]:
    """Per-channel normalisation for torchvision's transform; (None, None) for rgb (its defaults)."""
    if mode == "rgb":
        return None, None
    names = channel_names(mode, normals)
    mean = [RGB_MEAN["rgb".index(n)] if n in "rgb" else DEPTH_MEAN for n in names]
    std = [RGB_STD["rgb".index(n)] if n in "rgb" else DEPTH_STD for n in names]
    return mean, std


def depth_channel(depth_m: np.ndarray, depth_range: float) -> np.ndarray:
    """(H,W) float32 metres (0 = no reading) to the normalised depth channel (H,W) float32 in [0,1]."""
    d = np.asarray(depth_m, np.float32)
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        return np.zeros(d.shape, np.float32)
    med = float(np.median(d[valid]))
    out = np.clip(0.5 - (d - med) / (2.0 * depth_range), 0.0, 1.0)
    return np.where(valid, out, 0.0).astype(np.float32)


def normal_channels(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Surface normals (H,W,3) float32 encoded in [0,1] from depth (H,W) metres and intrinsics K (3,3).

    Central differences of the back-projected points; the normal faces the camera."""
    d = np.asarray(depth_m, np.float32)
    H, W = d.shape
    valid = np.isfinite(d) & (d > 0)
    d = np.where(valid, d, 0.0).astype(np.float32)
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    u = (np.arange(W, dtype=np.float32) - cx) / fx
    v = (np.arange(H, dtype=np.float32) - cy) / fy
    P = np.stack([u[None, :] * d, v[:, None] * d, d], axis=-1)   # (H,W,3) camera frame
    out = np.full((H, W, 3), 0.5, np.float32)
    if H < 3 or W < 3:
        return out
    du = P[1:-1, 2:] - P[1:-1, :-2]
    dv = P[2:, 1:-1] - P[:-2, 1:-1]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    c = d[1:-1, 1:-1]
    ok = (valid[1:-1, 1:-1] & valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1]
          & (np.abs(du[..., 2]) < 2 * EDGE_FRACTION * c) & (np.abs(dv[..., 2]) < 2 * EDGE_FRACTION * c)
          & (norm[..., 0] > 0))
    n = n / np.maximum(norm, 1e-12)
    flip = (n * P[1:-1, 1:-1]).sum(axis=-1) > 0  # make every normal face the camera (n . P < 0)
    n[flip] *= -1
    out[1:-1, 1:-1] = np.where(ok[..., None], 0.5 + 0.5 * n, 0.5)
    return out


def depth_features(depth_m: np.ndarray, K: np.ndarray, normals: bool, depth_range: float) -> np.ndarray:
    """The depth channels (H,W,C) float32 in [0,1]: depth, then the normals when asked."""
    feats = [depth_channel(depth_m, depth_range)[..., None]]
    if normals:
        feats.append(normal_channels(depth_m, K))
    return np.concatenate(feats, axis=-1)


def encode_input(color: np.ndarray | None, depth_m: np.ndarray | None, K: np.ndarray | None, mode: str,
                 normals: bool, depth_range: float):
    """`encode_input_array` as a torch tensor (C,H,W) float32 sharing its memory."""
    import torch  # lazy: the ONNX Runtime backend encodes its input here without torch (encode_input_array)

    return torch.from_numpy(encode_input_array(color, depth_m, K, mode, normals, depth_range))


def encode_input_array(color: np.ndarray | None, depth_m: np.ndarray | None, K: np.ndarray | None, mode: str,
                       normals: bool, depth_range: float) -> np.ndarray:
    """The network input (C,H,W) float32 in [0,1] for `mode` (see the module docstring).

    color: (H,W,3) uint8 RGB (rgb, rgbd).  depth_m: (H,W) float32 metres and K (3,3) pixels
    (depth, rgbd). A missing or mis-shaped piece is an InputError naming it."""
    check_mode(mode)
    parts = []
    shape = None
    if mode in ("rgb", "rgbd"):
        c = None if color is None else np.asarray(color)
        if c is None or c.ndim != 3 or c.shape[2] != 3 or c.dtype != np.uint8:
            raise InputError(f"color: expected an (H,W,3) uint8 RGB image, got "
                             f"{'nothing' if c is None else f'{c.dtype} {c.shape}'}")
        parts.append(c.astype(np.float32) / 255.0)
        shape = c.shape[:2]
    if mode in ("depth", "rgbd"):
        d = None if depth_m is None else np.asarray(depth_m)
        if d is None or d.ndim != 2:
            raise InputError(f"depth: segmentation.input={mode} needs an (H,W) depth image, got "
                             f"{'nothing' if d is None else d.shape}")
        if shape is not None and d.shape != shape:
            raise InputError(f"depth: {d.shape} differs from the colour image's {shape}")
        if K is None:
            raise InputError(f"intrinsics: segmentation.input={mode} needs the camera intrinsics")
        parts.append(depth_features(d, np.asarray(K, np.float64), normals, depth_range))
    img = np.concatenate(parts, axis=-1) if len(parts) > 1 else parts[0]
    return np.ascontiguousarray(img.transpose(2, 0, 1))


__all__ = ["INPUT_MODES", "channel_names", "mean_std", "encode_input", "encode_input_array", "depth_features",
           "depth_channel", "normal_channels", "check_mode"]
