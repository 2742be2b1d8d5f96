"""Pictures a person can judge: masks, labels and grasps drawn on the colour image."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .geometry import invert, project, transform_points
from .gripper import GripperGeometry
from .io import atomic_write_bytes
from .types import GraspSet, InstanceMasks, RGBDFrame


def _colour(i: int) -> tuple[int, int, int]:
    """A stable, distinct RGB colour per instance id (golden-angle hues)."""
    hsv = np.uint8([[[int(i * 137.508) % 180, 200, 255]]])
    return tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])


def gripper_outline(gripper: GripperGeometry, width: float) -> np.ndarray:
    """Line segments (S,2,3) of a gripper outline in the grasp frame: two fingers and the palm bar."""
    hw = width / 2 + gripper.finger_thickness / 2
    zt, zb = gripper.finger_depth / 2, -gripper.finger_depth / 2
    zp = zb - gripper.palm_depth
    return np.array([
        [[0, -hw, zt], [0, -hw, zb]],   # left finger
        [[0, hw, zt], [0, hw, zb]],     # right finger
        [[0, -hw, zb], [0, hw, zb]],    # palm bar
        [[0, 0, zb], [0, 0, zp]],       # wrist stub, towards the arm
    ])


def draw_scene(frame: RGBDFrame, masks: InstanceMasks | None, grasps: GraspSet, gripper: GripperGeometry,
               labels: dict[int, str] | None = None) -> np.ndarray:
    """RGB (H,W,3) uint8: the colour image with masks blended, labels, and world-frame grasps as outlines."""
    img = frame.color.astype(np.float32).copy()
    labels = labels or {}
    if masks is not None:
        for k in range(len(masks)):
            c = np.array(_colour(int(masks.instance_ids[k])), np.float32)
            m = masks.masks[k]
            img[m] = 0.55 * img[m] + 0.45 * c
    img = np.clip(img, 0, 255).astype(np.uint8)
    if masks is not None:
        for k in range(len(masks)):
            m = masks.masks[k].astype(np.uint8)
            contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            iid = int(masks.instance_ids[k])
            cv2.drawContours(img, contours, -1, _colour(iid), 1)
            ys, xs = np.nonzero(m)
            if len(xs):
                text = f"{iid}:{masks.labels[k]} {masks.scores[k]:.2f}"
                cv2.putText(img, text, (int(xs.min()), max(10, int(ys.min()) - 3)), cv2.FONT_HERSHEY_SIMPLEX,
                            0.4, (255, 255, 255), 1, cv2.LINE_AA)
    T_camera_world = invert(frame.T_world_camera)
    for i in range(len(grasps)):
        seg = gripper_outline(gripper, float(grasps.widths[i])).reshape(-1, 3)
        pts_cam = transform_points(T_camera_world @ grasps.poses[i], seg)
        if np.any(pts_cam[:, 2] <= 0):
            continue
        uv = project(pts_cam, frame.intrinsics).reshape(-1, 2, 2).round().astype(int)
        colour = (0, 255, 0) if i == 0 else (255, 200, 0)
        for a, b in uv:
            cv2.line(img, tuple(a), tuple(b), colour, 2 if i == 0 else 1, cv2.LINE_AA)
        label = labels.get(int(grasps.instance_ids[i]), "")
        cv2.putText(img, f"{label} {grasps.scores[i]:.2f}", tuple(uv[0, 0] + [3, 0]), cv2.FONT_HERSHEY_SIMPLEX,
                    0.35, colour, 1, cv2.LINE_AA)
    return img


def save_rgb(path: str | Path, rgb: np.ndarray) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    _imwrite(p, np.ascontiguousarray(rgb[:, :, ::-1]))
    return p


def _imwrite(p: Path, img: np.ndarray) -> None:
    """Encode by the suffix (cv2.imencode), then write atomically (`mrgpd.io.atomic_write_bytes`:
    never through a symbolic link, never half a file); an unknown suffix or an unwritable place
    is a one-line error."""
    try:
        ok, buf = cv2.imencode(p.suffix or ".none", img)
    except cv2.error:  # no encoder for the suffix
        ok = False
    if not ok:
        raise InputError(f"{p}: could not write the image: no encoder for its suffix (not a .png/.jpg name)")
    atomic_write_bytes(p, buf.tobytes())


def save_png16(path: str | Path, ids: np.ndarray) -> Path:
    """Write an (H,W) instance-id image as a 16-bit PNG (0 = background)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    _imwrite(p, np.asarray(ids, np.uint16))
    return p
