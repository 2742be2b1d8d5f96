"""PNG images: pixel budgets from the header before decoding, colour and 16-bit id images,
instance masks (`instances.png` + labels) and exclusion masks."""
from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..types import InstanceMasks
from .files import _default_max_pixels, read_bytes_limited, read_json

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_header(data: bytes, source: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk, without decoding it."""
    if len(data) < 26 or not data.startswith(_PNG_SIGNATURE) or data[12:16] != b"IHDR":
        raise InputError(f"{source}: not a PNG image")
    width, height = struct.unpack(">II", data[16:24])
    return width, height, data[24], data[25]


def check_image_budget(data: bytes, source: str, max_pixels: int | None = None) -> tuple[int, int]:
    """Refuse a PNG whose header says more than `max_pixels` (runtime.max_image_pixels) pixels,
    before it is decoded: a small zero-filled PNG can inflate to gigabytes. Returns (width, height)."""
    max_pixels = _default_max_pixels() if max_pixels is None else max_pixels
    width, height, _, _ = png_header(data, source)
    if width == 0 or height == 0:
        raise InputError(f"{source}: PNG header says {width}x{height} pixels")
    if width * height > max_pixels:
        raise InputError(f"{source}: {width}x{height} = {width * height} pixels is over the limit of {max_pixels} "
                         "(runtime.max_image_pixels)")
    return width, height


def _read_image(path: Path, flags: int, max_pixels: int | None = None) -> np.ndarray:
    max_pixels = _default_max_pixels() if max_pixels is None else max_pixels
    # A PNG is at most a little larger than its raw pixels (8 bytes each at most here).
    data = read_bytes_limited(path, 8 * max_pixels + (1 << 20), "PNG image")
    check_image_budget(data, str(path), max_pixels)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise InputError(f"{path}: not a readable PNG image")
    return img


def read_exclude_mask(path: str | Path, shape: tuple[int, int], max_pixels: int | None = None) -> np.ndarray:
    """(H,W) bool of an exclusion-mask PNG (any bit depth; non-zero pixels excluded), checked against `shape`."""
    p = Path(path)
    img = _read_image(p, cv2.IMREAD_UNCHANGED, max_pixels)
    if img.ndim == 3:
        img = img.max(axis=2)
    if img.shape != tuple(shape):
        raise InputError(f"{p}: exclusion mask is {img.shape[1]}x{img.shape[0]} but the depth is {shape[1]}x{shape[0]}")
    return img > 0


def decode_png(data: bytes, source: str, max_pixels: int | None = None) -> np.ndarray:
    """PNG bytes to an array with its bit depth kept; the pixel budget is checked first."""
    check_image_budget(data, source, max_pixels)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{source}: not a readable PNG image")
    return img


def _encode_png(img: np.ndarray, path: Path) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise InputError(f"{path}: could not encode PNG")
    return buf.tobytes()


# Masks are (K,H,W) bool: K x H x W bytes is bounded, so that a noisy id image cannot exhaust memory
# (256 instances of a 640x480 image is 79 MB).
MAX_MASK_BYTES = 256 * 640 * 480


def parse_labels(data, source: str) -> dict[int, str]:
    """Class labels of instance ids: {"3": "mug", ...} or an objects.json-style list of
    {"instance_id": 3, "class": "mug", ...}; an InputError naming `source` otherwise."""
    items = []
    if isinstance(data, dict):
        items = list(data.items())
    elif isinstance(data, list):
        for i, o in enumerate(data):
            if not isinstance(o, dict) or "instance_id" not in o or "class" not in o:
                raise InputError(f"{source}: entry {i}: expected an object with 'instance_id' and 'class'")
            items.append((o["instance_id"], o["class"]))
    else:
        raise InputError(f"{source}: expected {{instance id: class}} or a list of {{instance_id, class}}")
    out: dict[int, str] = {}
    for key, label in items:
        try:
            iid = int(key) if not isinstance(key, (bool, float)) else None
        except (TypeError, ValueError):
            iid = None
        if iid is None or iid <= 0 or iid > 65535:
            raise InputError(f"{source}: instance id {key!r} is not an integer in 1..65535")
        if not isinstance(label, str) or not label:
            raise InputError(f"{source}: the class of instance {iid} must be a non-empty string, got {label!r}")
        out[iid] = label
    return out


def instance_masks_from_png(ids: np.ndarray, labels: dict[int, str] | None, shape: tuple[int, int],
                            source: str):
    """An 8- or 16-bit single-channel instance-id image (0 = background) of an image of `shape`
    (H,W) to `InstanceMasks` (scores 1; ids without a label are 'object')."""
    if ids.ndim != 2 or ids.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{source}: expected a single-channel 8- or 16-bit instance-id PNG, got "
                         f"{ids.dtype} {ids.shape}")
    if ids.shape != tuple(shape):
        raise InputError(f"{source}: size {ids.shape[1]}x{ids.shape[0]} differs from the "
                         f"{shape[1]}x{shape[0]} depth image")
    n = int(np.count_nonzero(np.bincount(ids.reshape(-1))[1:]))
    if n * ids.size > MAX_MASK_BYTES:
        raise InputError(f"{source}: {n} instance ids in a {ids.shape[1]}x{ids.shape[0]} image is more than "
                         f"{MAX_MASK_BYTES * 1e-6:.0f} MB of masks (256 instances at 640x480)")
    return InstanceMasks.from_id_image(ids.astype(np.uint16), labels)


def read_instance_masks(path: str | Path, labels_path: str | Path | None, shape: tuple[int, int]):
    """`detect --masks-in instances.png [--labels labels.json]`: another segmenter's masks."""
    p = Path(path)
    ids = _read_image(p, cv2.IMREAD_UNCHANGED)
    labels = parse_labels(read_json(Path(labels_path)), str(labels_path)) if labels_path else None
    return instance_masks_from_png(ids, labels, shape, str(p))
