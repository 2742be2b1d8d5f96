"""graspnetAPI's GraspGroup array (N,17) float32, as graspnet-baseline's `GraspGroup.save_npy`
dumps it: score, width, height, depth, rotation (9, row-major), translation (3), object_id; in
graspnetAPI's hand frame, the camera frame by default (what GraspNet's evaluation reads)."""
from __future__ import annotations

import io as _io
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..gripper import GripperGeometry
from ..types import GraspSet

GRASPNET_COLUMNS = 17


# ---- graspnet ------------------------------------------------------------------------------
def to_graspnet(grasps: GraspSet, gripper: GripperGeometry) -> np.ndarray:
    """(N,17) float32 graspnetAPI GraspGroup array (types.GraspSet.to_graspnet_array), in grasps.frame."""
    return grasps.to_graspnet_array(gripper.finger_depth, gripper.hand_height).astype(np.float32)


def graspnet_bytes(arr: np.ndarray) -> bytes:
    """The .npy file's bytes of an (N,17) array."""
    buf = _io.BytesIO()
    np.save(buf, np.asarray(arr), allow_pickle=False)
    return buf.getvalue()


def read_graspnet(path: str | Path, gripper: GripperGeometry, frame: str = "camera") -> GraspSet:
    """Our reader of a graspnet (N,17) .npy (ours or graspnet-baseline's): grasps in the grasp frame.

    Nothing in the file is executed (allow_pickle=False); a wrong shape, non-finite values,
    a rotation that is not one, or a negative width is an InputError naming the file.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: graspnet file not found")
    try:
        arr = np.load(p, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise InputError(f"{p}: not a numeric .npy array ({e})") from None
    if arr.dtype.kind not in "fiu" or arr.ndim != 2 or arr.shape[1] != GRASPNET_COLUMNS:
        raise InputError(f"{p}: expected a numeric (N,{GRASPNET_COLUMNS}) graspnet array, got {arr.dtype} "
                         f"{arr.shape}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{p}: contains NaN or infinite values")
    R = arr[:, 4:13].reshape(-1, 3, 3)
    bad = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2)) > 1e-4 if len(arr) else np.zeros(0, bool)
    bad |= np.linalg.det(R) < 0 if len(arr) else bad
    if np.any(bad):
        raise InputError(f"{p}: row {int(np.argmax(bad))} has a rotation that is not a rotation")
    if np.any(arr[:, 1] < 0):
        raise InputError(f"{p}: row {int(np.argmax(arr[:, 1] < 0))} has a negative width")
    return GraspSet.from_graspnet_array(arr, gripper.finger_depth, frame)
