"""Pictures a person can judge: masks and grasps drawn on the colour image, with a legend beside it.

The picture is the colour image (masks blended in, their outlines in each instance's colour, the
grasps as gripper outlines coloured by score on a fixed scale: `score_rgb`) and, to its right, a
legend panel: one row per object (its mask colour, id, class and mask score) and one per grasp
("1 mug 0.97"). On the image each grasp carries only its number, small on a dark tag, placed
where it overlaps no other number (`place_labels`), so no text is ever drawn over other text.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .colours import instance_rgb, score_rgb
from .errors import InputError
from .geometry import invert, project, transform_points
from .gripper import GripperGeometry
from .io import atomic_write_bytes
from .types import GraspSet, InstanceMasks, RGBDFrame

# The grasp colour scale, absolute (the same score is the same colour in every picture and 3D
# view): (score, R, G, B) stops, linear between them, scores clipped to [0, 1].
FONT = cv2.FONT_HERSHEY_SIMPLEX
NUMBER_SCALE = 0.4     # cv2 font scale of the grasp numbers on the image
LEGEND_SCALE = 0.42    # and of the legend's rows
PANEL_RGB = (32, 32, 36)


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


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,M) bool: whether boxes a (N,4) and b (M,4), (x0, y0, x1, y1) pixels with x1, y1
    exclusive, share any pixel."""
    a, b = np.asarray(a).reshape(-1, 4)[:, None], np.asarray(b).reshape(-1, 4)[None]
    return ((a[..., 0] < b[..., 2]) & (b[..., 0] < a[..., 2]) & (a[..., 1] < b[..., 3])
            & (b[..., 1] < a[..., 3]))


def place_labels(anchors: np.ndarray, sizes: np.ndarray, shape: tuple[int, int], gap: int = 1,
                 avoid: np.ndarray | None = None) -> np.ndarray:
    """Boxes (N,4) int (x0, y0, x1, y1; x1, y1 exclusive) for N labels of `sizes` (N,2) (w, h) pixels,
    each as near its anchor (N,2) (u, v) pixels as it can be while inside the (H,W) image and at
    least `gap` pixels from every label placed before it (in order: the first gets the best place).
    `avoid` (M,4): boxes a label should not cover (the anchors), given up where nothing else fits.
    A label with no room at all gets the row (-1, -1, -1, -1): it is not to be drawn."""
    h_img, w_img = shape
    anchors = np.asarray(anchors, np.float64).reshape(-1, 2)
    sizes = np.asarray(sizes, np.int64).reshape(-1, 2)
    taken = np.zeros((h_img, w_img), np.uint8)    # placed labels, grown by `gap`
    soft = np.zeros((h_img, w_img), np.uint8)
    for x0, y0, x1, y1 in np.asarray(avoid if avoid is not None else np.zeros((0, 4)), np.int64):
        soft[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = 1
    out = np.full((len(anchors), 4), -1, np.int64)
    for i, ((u, v), (w, h)) in enumerate(zip(anchors, sizes)):
        if w > w_img or h > h_img:
            continue
        # Free top-left corners (y, x): the box's sum in the summed-area table is 0.
        busy = []
        for grid in (taken | soft, taken):
            S = cv2.integral(grid)                 # (H+1,W+1) int32
            busy = S[h:, w:] - S[:-h, w:] - S[h:, :-w] + S[:-h, :-w]
            if not busy.all():
                break
        if busy.all():
            continue
        ys, xs = np.nonzero(busy == 0)
        d2 = (xs + w / 2 - u) ** 2 + (ys + h / 2 - v) ** 2
        k = int(np.argmin(d2))
        x0, y0 = int(xs[k]), int(ys[k])
        out[i] = (x0, y0, x0 + w, y0 + h)
        taken[max(0, y0 - gap):y0 + h + gap, max(0, x0 - gap):x0 + w + gap] = 1
    return out


def _text_size(text: str, scale: float) -> tuple[int, int, int]:
    """(width, height above the baseline, baseline) in pixels of `text` drawn with thickness 1."""
    (w, h), base = cv2.getTextSize(text, FONT, scale, 1)
    return w, h, base


def _number_tag(img: np.ndarray, text: str, box, colour) -> None:
    """`text` (white) in `box` (x0, y0, x1, y1; exclusive ends) on a dark tag edged in `colour`, so
    it reads on any background and says its grasp's score colour."""
    x0, y0, x1, y1 = (int(v) for v in box)
    cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), PANEL_RGB, -1)
    cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), tuple(int(c) for c in colour), 1)
    tw, th, base = _text_size(text, NUMBER_SCALE)
    org = (x0 + (x1 - x0 - tw) // 2, y0 + (y1 - y0 + th - base) // 2 + 1)
    cv2.putText(img, text, org, FONT, NUMBER_SCALE, (255, 255, 255), 1, cv2.LINE_AA)


def _legend(rows: list[tuple[str, tuple[int, int, int] | None]], height: int, scale: float = LEGEND_SCALE
            ) -> tuple[np.ndarray, np.ndarray]:
    """The legend panel, RGB (height, W', 3) uint8, and each row's text box (R,4) in it: rows top
    to bottom in columns as tall as the panel, a row = a colour swatch (or none: a heading) and text."""
    pad, sw = 6, 10
    line = max(_text_size("Ag", scale)[1] + _text_size("Ag", scale)[2] + 5, sw + 3)
    per_col = max(1, (height - 2 * pad) // line)
    widths = np.array([_text_size(t, scale)[0] + (sw + 5 if c is not None else 0) for t, c in rows] or [0])
    n_cols = max(1, -(-len(rows) // per_col))
    col_w = [int(widths[j * per_col:(j + 1) * per_col].max()) + 2 * pad for j in range(n_cols)]
    panel = np.empty((height, max(sum(col_w), 1), 3), np.uint8)
    panel[:] = PANEL_RGB
    boxes = np.zeros((len(rows), 4), np.int64)
    for r, (text, colour) in enumerate(rows):
        j, k = divmod(r, per_col)
        x, y = sum(col_w[:j]) + pad, pad + k * line
        if colour is not None:
            cv2.rectangle(panel, (x, y + (line - sw) // 2), (x + sw - 1, y + (line - sw) // 2 + sw - 1),
                          tuple(int(c) for c in colour), -1)
            x += sw + 5
        tw, th, base = _text_size(text, scale)
        oy = y + (line + th - base) // 2
        cv2.putText(panel, text, (x, oy), FONT, scale, (235, 235, 235) if colour is not None else (170, 200, 255),
                    1, cv2.LINE_AA)
        boxes[r] = (x, oy - th, x + tw, oy + base)
    return panel, boxes


def draw_scene_layout(frame: RGBDFrame, masks: InstanceMasks | None, grasps: GraspSet, gripper: GripperGeometry,
                      labels: dict[int, str] | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """`draw_scene`'s picture and where its text went: {"image": (4,) the colour image's box,
    "numbers": (N,4) each grasp number's box (-1 rows: not drawn, out of view or no room),
    "legend": (R,4) each legend row's text box}, all (x0, y0, x1, y1) pixels of the picture,
    x1, y1 exclusive."""
    img = frame.color.astype(np.float32).copy()
    h_img, w_img = img.shape[:2]
    labels = labels or {}
    if masks is not None:
        for k in range(len(masks)):
            c = np.array(instance_rgb(int(masks.instance_ids[k])), np.float32)
            m = masks.masks[k]
            img[m] = 0.55 * img[m] + 0.45 * c
    img = np.clip(img, 0, 255).astype(np.uint8)
    rows: list[tuple[str, tuple[int, int, int] | None]] = []
    if masks is not None and len(masks):
        rows.append(("objects (id class mask score)", None))
        for k in range(len(masks)):
            m = masks.masks[k].astype(np.uint8)
            contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            iid = int(masks.instance_ids[k])
            cv2.drawContours(img, contours, -1, instance_rgb(iid), 1)
            rows.append((f"{iid} {masks.labels[k]} {masks.scores[k]:.2f}", instance_rgb(iid)))
    colours = score_rgb(grasps.scores)
    T_camera_world = invert(frame.T_world_camera)
    anchors = np.full((len(grasps), 2), np.nan)
    for i in range(len(grasps)):
        T = T_camera_world @ grasps.poses[i]
        seg = gripper_outline(gripper, float(grasps.widths[i])).reshape(-1, 3)
        pts_cam = transform_points(T, np.vstack([seg, np.zeros((1, 3))]))  # the outline and the grasp centre
        if np.any(pts_cam[:, 2] <= 0):
            continue
        uv = project(pts_cam, frame.intrinsics)
        anchors[i] = uv[-1]
        colour = tuple(int(c) for c in colours[i])
        for a, b in uv[:-1].reshape(-1, 2, 2).round().astype(int):
            cv2.line(img, tuple(a), tuple(b), colour, 2 if i == 0 else 1, cv2.LINE_AA)
    # Numbers: beside each grasp's centre, never on another number (nor, where there is room, on
    # another grasp's centre); one placed away from its grasp gets a thin leader line.
    seen = np.isfinite(anchors[:, 0]) & (anchors[:, 0] >= 0) & (anchors[:, 0] < w_img) \
        & (anchors[:, 1] >= 0) & (anchors[:, 1] < h_img)
    pad = 3
    texts = [str(i + 1) for i in range(len(grasps))]
    sizes = np.array([[_text_size(t, NUMBER_SCALE)[0] + 2 * pad, sum(_text_size(t, NUMBER_SCALE)[1:]) + 2 * pad]
                      for t in texts], np.int64).reshape(-1, 2)
    a = np.round(anchors[seen]).astype(np.int64)
    marks = np.c_[a - 4, a + 5]  # keep each grasp's centre visible
    numbers = np.full((len(grasps), 4), -1, np.int64)
    numbers[seen] = place_labels(anchors[seen], sizes[seen], (h_img, w_img), avoid=marks)
    for i in np.flatnonzero(numbers[:, 0] >= 0):
        x0, y0, x1, y1 = numbers[i]
        centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        if np.hypot(*(centre - anchors[i])) > max(x1 - x0, y1 - y0):
            near = np.clip(anchors[i], [x0, y0], [x1 - 1, y1 - 1]).round().astype(int)
            cv2.line(img, tuple(near), tuple(anchors[i].round().astype(int)), (230, 230, 230), 1, cv2.LINE_AA)
    for i in np.flatnonzero(numbers[:, 0] >= 0):
        _number_tag(img, texts[i], numbers[i], colours[i])
    if len(grasps):
        rows.append(("grasps: # class score (red 0, yellow .5, green 1)", None))
        for i in range(len(grasps)):
            name = labels.get(int(grasps.instance_ids[i]), "") or f"object {int(grasps.instance_ids[i])}"
            hidden = "" if numbers[i, 0] >= 0 else (" (not in view)" if not seen[i] else " (no room)")
            rows.append((f"{i + 1} {name} {grasps.scores[i]:.2f}{hidden}", tuple(int(c) for c in colours[i])))
    layout = {"image": np.array([0, 0, w_img, h_img]), "numbers": numbers, "legend": np.zeros((0, 4), np.int64)}
    if not rows:
        return img, layout
    panel, boxes = _legend(rows, h_img)
    layout["legend"] = boxes + [w_img, 0, w_img, 0]
    return np.concatenate([img, panel], axis=1), layout


def draw_scene(frame: RGBDFrame, masks: InstanceMasks | None, grasps: GraspSet, gripper: GripperGeometry,
               labels: dict[int, str] | None = None) -> np.ndarray:
    """RGB (H, W + legend width, 3) uint8: the colour image with masks blended and outlined, the
    world-frame grasps as outlines coloured by score and numbered, and the legend panel to its
    right (`draw_scene_layout` says where each piece of text went)."""
    return draw_scene_layout(frame, masks, grasps, gripper, labels)[0]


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
