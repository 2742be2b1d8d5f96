"""Training data for the segmenter: recorded scenes and COCO-format JSON.

Two sources give raw samples (colour + instance masks + class indices):
`SceneFolderSource` reads recorded scenes (docs/FORMATS.md, "Recorded scene": instances.png and the
classes in objects.json); `CocoSource` reads COCO instance annotations, polygons or RLE,
which is what labelme (via labelme2coco), CVAT and most labelling tools export.
`SegmentationDataset` resizes them to the network's input size, augments them (flip,
colour jitter, scale), encodes the input mode's channels (colour, depth, normals; see
mrgpd.segmentation.inputs) and returns what torchvision's Mask R-CNN trains on. With a
`cache_dir`, the decoded and resized samples are kept there (.npz) and read from it after.

Classes: with the generic class ("object") in the class list, an instance of any class not
in the list is trained as "object"; without it, such an instance is an error.

Randomness: item k of a `SegmentationDataset` is the same whatever the worker or the
order of calls: the scene is taken from a permutation seeded by (seed, epoch) and the
augmentation from a generator seeded by (seed, k).
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from pycocotools.coco import COCO

from ..errors import InputError
from ..io import atomic_write_bytes, list_scenes, npz_bytes, read_scene
from . import GENERIC_CLASS
from .inputs import check_mode, encode_input


@dataclass
class Sample:
    """One raw training image.

    color: (H,W,3) uint8 RGB.  masks: (K,H,W) bool.  labels: (K,) int64 class indices,
    1-based (0 is the background).  name: where it came from (for errors and logs).
    depth_m: (H,W) float32 metres (0 = no reading) and K: (3,3) intrinsics in pixels, where
    the source has depth (recorded scenes), else None.
    """

    color: np.ndarray
    masks: np.ndarray
    labels: np.ndarray
    name: str
    depth_m: np.ndarray | None = None
    K: np.ndarray | None = None


def class_index(class_names: list[str]) -> tuple[dict, int | None]:
    """(class name -> 1-based label, the generic class's label or None)."""
    index = {c: i + 1 for i, c in enumerate(class_names)}
    return index, index.get(GENERIC_CLASS)


class SceneFolderSource:
    """Recorded scene folders; `roots` are dataset folders (or scene folders).

    Scenes without ground truth (instances.png and objects.json) are left out and counted
    in `skipped` (e.g. one still being written by `mrgpd record`). Every object class must
    be in `class_names` (background excluded), or the scene's objects.json is named in an
    `InputError`. `object_sets`: further folders the scenes' meshes may lie in
    (`io.object_set_folders(cfg.sim.object_set)`, as `io.read_scene` takes them).
    """

    def __init__(self, roots: list[str | Path] | str | Path, class_names: list[str], object_sets=()) -> None:
        roots = [roots] if isinstance(roots, (str, Path)) else list(roots)
        scenes = [s for r in roots for s in list_scenes(r)]
        self.scenes: list[Path] = [s for s in scenes if (s / "instances.png").exists() and (s / "objects.json").exists()]
        self.skipped = len(scenes) - len(self.scenes)
        if not self.scenes:
            raise InputError(f"{roots[0]}: no scenes with ground truth (instances.png and objects.json)")
        self.class_names = list(class_names)
        self._index, self._generic = class_index(self.class_names)
        self.object_sets = list(object_sets)

    def __len__(self) -> int:
        return len(self.scenes)

    def cache_key(self, i: int) -> str:
        """What identifies image i's content for the training cache (path and modification time)."""
        p = self.scenes[i]
        return f"{p}|{os.stat(p).st_mtime_ns}"

    def load(self, i: int) -> Sample:
        path = self.scenes[i]
        frame = read_scene(path, object_sets=self.object_sets)
        if frame.instances is None:
            raise InputError(f"{path / 'instances.png'}: missing; training scenes need ground-truth instances")
        classes = {o.instance_id: o.label for o in frame.objects}
        ids = [int(v) for v in np.unique(frame.instances) if v != 0]
        labels = []
        for iid in ids:
            name = classes.get(iid)
            if name not in self._index and self._generic is not None:
                labels.append(self._generic)  # not a named class: a generic object
                continue
            if name not in self._index:
                raise InputError(f"{path / 'objects.json'}: instance {iid} has class {name!r}, which is not one of "
                                 f"the {len(self.class_names)} training classes")
            labels.append(self._index[name])
        masks = (np.stack([frame.instances == iid for iid in ids]) if ids
                 else np.zeros((0,) + frame.instances.shape, bool))
        return Sample(frame.color, masks, np.array(labels, np.int64), str(path), frame.depth_m, frame.intrinsics.K)


def scene_class_names(roots: list[str | Path]) -> list[str]:
    """The sorted class names found in the objects.json files of the scenes under `roots`."""
    names: set[str] = set()
    for r in roots:
        for s in list_scenes(r):
            p = s / "objects.json"
            if p.exists():
                with open(p) as f:
                    names.update(str(o.get("class", "")) for o in json.load(f))
    return sorted(n for n in names if n)


def object_set_class_names(cfg) -> list[str] | None:
    """The class names of the simulator's object set (`cfg.sim.object_set`), or None when the
    simulator package is not there."""
    try:
        from ..sim.objects import load_object_set  # lazy: mrgpd.sim loads the simulator (PyBullet, trimesh)
    except ImportError:
        return None
    return load_object_set(cfg.sim.object_set).classes


class CocoSource:
    """COCO instance annotations (`segmentation` as polygons, RLE or uncompressed RLE).

    `class_names` default to the categories sorted by id; a category not among given
    `class_names` is an error. Crowd annotations are skipped; images without annotations
    are kept (as negatives).
    """

    def __init__(self, json_path: str | Path, images_dir: str | Path, class_names: list[str] | None = None) -> None:
        json_path, self.images_dir = Path(json_path), Path(images_dir)
        if not json_path.exists():
            raise InputError(f"{json_path}: COCO annotation file not found")
        if not self.images_dir.is_dir():
            raise InputError(f"{self.images_dir}: image folder not found")
        try:
            with open(json_path) as f:
                data = json.load(f)
        except json.JSONDecodeError as e:
            raise InputError(f"{json_path}: not valid JSON ({e.msg} at line {e.lineno})") from None
        for key in ("images", "annotations", "categories"):
            if key not in data:
                raise InputError(f"{json_path}: missing field '{key}' (not COCO instance annotations)")
        coco = COCO()
        coco.dataset = data
        coco.createIndex()
        self.coco, self.json_path = coco, json_path
        cats = sorted(coco.loadCats(coco.getCatIds()), key=lambda c: c["id"])
        self.class_names = list(class_names) if class_names is not None else [c["name"] for c in cats]
        index, generic = class_index(self.class_names)
        self._cat_to_label = {}
        for c in cats:
            if c["name"] not in index and generic is not None:
                self._cat_to_label[c["id"]] = generic
                continue
            if c["name"] not in index:
                raise InputError(f"{json_path}: category {c['name']!r} is not one of the training classes")
            self._cat_to_label[c["id"]] = index[c["name"]]
        self.image_ids = sorted(coco.getImgIds())

    def __len__(self) -> int:
        return len(self.image_ids)

    def cache_key(self, i: int) -> str:
        """What identifies image i's content for the training cache (image, annotations, times)."""
        p = self.images_dir / self.coco.loadImgs(self.image_ids[i])[0]["file_name"]
        stamp = os.stat(p).st_mtime_ns if p.exists() else 0
        return f"{p}|{stamp}|{self.json_path}|{os.stat(self.json_path).st_mtime_ns}|{self.image_ids[i]}"

    def load(self, i: int) -> Sample:
        info = self.coco.loadImgs(self.image_ids[i])[0]
        path = self.images_dir / info["file_name"]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"{path}: image listed in {self.json_path.name} is missing or unreadable")
        H, W = bgr.shape[:2]
        if (info.get("height", H), info.get("width", W)) != (H, W):
            raise InputError(f"{path}: image is {W}x{H} but {self.json_path.name} says "
                             f"{info.get('width')}x{info.get('height')}")
        anns = [a for a in self.coco.loadAnns(self.coco.getAnnIds(imgIds=info["id"])) if not a.get("iscrowd", 0)]
        masks, labels = [], []
        for a in anns:
            if a["category_id"] not in self._cat_to_label:
                raise InputError(f"{self.json_path}: annotation {a.get('id')} has unknown category_id {a['category_id']}")
            m = self.coco.annToMask(a).astype(bool)
            if m.any():
                masks.append(m)
                labels.append(self._cat_to_label[a["category_id"]])
        masks_arr = np.stack(masks) if masks else np.zeros((0, H, W), bool)
        return Sample(np.ascontiguousarray(bgr[:, :, ::-1]), masks_arr, np.array(labels, np.int64), str(path))


@dataclass
class Augment:
    """Training augmentation. scale: zoom factor range about a random centre (the image
    keeps its size); brightness/contrast/saturation: +- relative change; hue_deg: +- shift."""

    hflip: float = 0.5
    scale: tuple = (0.75, 1.33)
    brightness: float = 0.25
    contrast: float = 0.25
    saturation: float = 0.3
    hue_deg: float = 6.0


def _jitter_colour(color: np.ndarray, aug: Augment, rng: np.random.Generator) -> np.ndarray:
    img = color.astype(np.float32)
    img *= 1.0 + rng.uniform(-aug.brightness, aug.brightness)
    mean = img.mean()
    img = (img - mean) * (1.0 + rng.uniform(-aug.contrast, aug.contrast)) + mean
    img = np.clip(img, 0, 255).astype(np.uint8)
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV).astype(np.float32)  # OpenCV hue is 0..180 (2 degrees a unit)
    hsv[..., 0] = np.mod(hsv[..., 0] + rng.uniform(-aug.hue_deg, aug.hue_deg) / 2.0, 180.0)
    hsv[..., 1] = np.clip(hsv[..., 1] * (1.0 + rng.uniform(-aug.saturation, aug.saturation)), 0, 255)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)


def _zoom(color: np.ndarray, masks: np.ndarray, factor: float, rng: np.random.Generator, depth=None):
    """Zoom by `factor` about a random centre, keeping the image size (borders filled grey; depth,
    when given, nearest-neighbour with no reading at the borders). Returns (color, masks, depth,
    the (3,3) pixel map applied)."""
    H, W = color.shape[:2]
    cx, cy = rng.uniform(0.3, 0.7) * W, rng.uniform(0.3, 0.7) * H
    A = np.array([[factor, 0.0, (1 - factor) * cx], [0.0, factor, (1 - factor) * cy]])
    color = cv2.warpAffine(color, A, (W, H), flags=cv2.INTER_LINEAR, borderValue=(124, 116, 104))
    masks = np.stack([cv2.warpAffine(m.astype(np.uint8), A, (W, H), flags=cv2.INTER_NEAREST) > 0 for m in masks]) \
        if len(masks) else masks
    if depth is not None:
        depth = cv2.warpAffine(depth, A, (W, H), flags=cv2.INTER_NEAREST, borderValue=0.0)
    return color, masks, depth, np.vstack([A, [0.0, 0.0, 1.0]])


def resize_depth(depth_m: np.ndarray, K: np.ndarray, width: int, height: int):
    """Depth (H,W) resized to (height,width) nearest-neighbour (no mixing across edges), and K (3,3) with it."""
    H, W = depth_m.shape
    if (W, H) == (width, height):
        return depth_m, K
    sx, sy = width / W, height / H
    S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return cv2.resize(depth_m, (width, height), interpolation=cv2.INTER_NEAREST), S @ K


def resize_sample(color: np.ndarray, masks: np.ndarray, width: int, height: int):
    """Fit (aspect kept) inside width x height, as the network's own transform would."""
    H, W = color.shape[:2]
    s = min(width / W, height / H)
    w, h = max(1, round(W * s)), max(1, round(H * s))
    if (w, h) == (W, H):
        return color, masks
    color = cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA)
    masks = np.stack([cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0 for m in masks]) \
        if len(masks) else np.zeros((0, h, w), bool)
    return color, masks


def masks_to_boxes(masks: np.ndarray) -> np.ndarray:
    """(K,H,W) bool to (K,4) float32 boxes x1,y1,x2,y2 in pixels (x2, y2 exclusive)."""
    if len(masks) == 0:
        return np.zeros((0, 4), np.float32)
    rows, cols = masks.any(axis=2), masks.any(axis=1)
    y1, x1 = rows.argmax(axis=1), cols.argmax(axis=1)
    y2 = masks.shape[1] - rows[:, ::-1].argmax(axis=1)
    x2 = masks.shape[2] - cols[:, ::-1].argmax(axis=1)
    return np.stack([x1, y1, x2, y2], axis=1).astype(np.float32)


class SegmentationDataset(torch.utils.data.Dataset):
    """Samples as torchvision detection pairs `(image (3,h,w) float [0,1], target)` with
    target = {'boxes' (K,4) float32, 'labels' (K,) int64, 'masks' (K,h,w) uint8}, at the
    network input size (`width` x `height`, aspect kept).

    `length` (default: the source's size) lets an infinite-looking stream run over many
    epochs; `augment=None` switches augmentation off. Instances smaller than `min_area`
    pixels after resizing and augmenting are dropped (a few pixels cannot make a box).
    `input_mode`, `depth_normals`, `depth_range`: the channels of the image (as
    `segmentation.input` etc.; depth modes need sources with depth). `cache_dir`: keep each
    decoded, resized sample there and read it from there afterwards.
    """

    def __init__(self, sources: list, width: int, height: int, augment: Augment | None = None, seed: int = 0,
                 length: int | None = None, shuffle: bool = True, min_area: int = 12, input_mode: str = "rgb",
                 depth_normals: bool = True, depth_range: float = 0.25, cache_dir: str | Path | None = None) -> None:
        self.sources = list(sources)
        self._offsets = np.cumsum([0] + [len(s) for s in self.sources])
        self.size = int(self._offsets[-1])
        if self.size == 0:
            raise InputError("segmentation training data: no images found")
        self.width, self.height = width, height
        self.augment, self.seed, self.shuffle, self.min_area = augment, seed, shuffle, min_area
        self.length = self.size if length is None else int(length)
        self.input_mode, self.depth_normals, self.depth_range = check_mode(input_mode), depth_normals, depth_range
        self.cache_dir = Path(cache_dir) if cache_dir else None
        if self.cache_dir is not None:
            self.cache_dir.mkdir(parents=True, exist_ok=True)

    def __len__(self) -> int:
        return self.length

    def raw(self, i: int) -> Sample:
        s = int(np.searchsorted(self._offsets, i, side="right") - 1)
        return self.sources[s].load(int(i - self._offsets[s]))

    def index_of(self, k: int) -> int:
        """The raw image behind item k: epoch k // size of a permutation seeded by (seed, epoch)."""
        if not self.shuffle:
            return k % self.size
        perm = np.random.default_rng([self.seed, k // self.size]).permutation(self.size)
        return int(perm[k % self.size])

    def resized(self, i: int) -> Sample:
        """Raw image `i` at the network's input size (from the cache when there is one)."""
        path = None
        if self.cache_dir is not None:
            s = int(np.searchsorted(self._offsets, i, side="right") - 1)
            src = self.sources[s]
            name = src.cache_key(int(i - self._offsets[s])) if hasattr(src, "cache_key") else None
            if name is not None:
                key = hashlib.sha1(f"{name}|{self.width}x{self.height}".encode()).hexdigest()
                path = self.cache_dir / f"{key}.npz"
                if path.exists():
                    return _read_cached(path)
        sample = self.raw(i)
        color, masks = resize_sample(sample.color, sample.masks, self.width, self.height)
        depth, K = sample.depth_m, sample.K
        if depth is not None:
            depth, K = resize_depth(np.asarray(depth, np.float32), np.asarray(K, np.float64),
                                    color.shape[1], color.shape[0])
        out = Sample(color, masks, sample.labels, sample.name, depth, K)
        if path is not None:
            _write_cached(path, out)
        return out

    def __getitem__(self, k: int):
        sample = self.resized(self.index_of(int(k)))
        color, masks, labels = sample.color, sample.masks, sample.labels
        depth, K = sample.depth_m, sample.K
        if self.input_mode != "rgb" and depth is None:
            raise InputError(f"{sample.name}: segmentation.input={self.input_mode} needs depth, and this "
                             "training image has none")
        if self.input_mode == "rgb":
            depth = None
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, 1, int(k)])
            aug = self.augment
            if rng.random() < aug.hflip:
                color, masks = np.ascontiguousarray(color[:, ::-1]), np.ascontiguousarray(masks[:, :, ::-1])
                if depth is not None:  # the image of a mirrored world: cx mirrored, so normals' x flips too
                    depth = np.ascontiguousarray(depth[:, ::-1])
                    K = K.copy()
                    K[0, 2] = color.shape[1] - 1.0 - K[0, 2]
            lo, hi = aug.scale
            factor = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
            color, masks, depth, A = _zoom(color, masks, factor, rng, depth)
            if depth is not None:
                K = A @ K
            color = _jitter_colour(color, aug, rng)
        keep = masks.sum(axis=(1, 2)) >= self.min_area
        masks, labels = masks[keep], labels[keep]
        if self.input_mode == "rgb":
            image = torch.from_numpy(np.ascontiguousarray(color)).permute(2, 0, 1).float().div_(255.0)
        else:
            image = encode_input(color, depth, K, self.input_mode, self.depth_normals, self.depth_range)
        target = {"boxes": torch.from_numpy(masks_to_boxes(masks)),
                  "labels": torch.from_numpy(np.asarray(labels, np.int64)),
                  "masks": torch.from_numpy(masks.astype(np.uint8))}
        return image, target


def _write_cached(path: Path, s: Sample) -> None:
    atomic_write_bytes(path, npz_bytes(
        color=s.color, masks=np.packbits(s.masks, axis=-1), shape=np.array(s.masks.shape, np.int64),
        labels=s.labels, depth=np.zeros(0, np.float32) if s.depth_m is None else s.depth_m,
        K=np.zeros(0) if s.K is None else s.K, name=np.array(s.name)))


def _read_cached(path: Path) -> Sample:
    """A cached sample (.npz of plain arrays, read without pickle: files are data)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            shape = tuple(int(v) for v in z["shape"])
            masks = np.unpackbits(z["masks"], axis=-1, count=shape[-1]).astype(bool).reshape(shape)
            depth = z["depth"] if z["depth"].size else None
            K = z["K"] if z["K"].size else None
            return Sample(z["color"], masks, z["labels"].astype(np.int64), str(z["name"]), depth, K)
    except (OSError, KeyError, ValueError) as e:
        raise InputError(f"{path}: unreadable training cache entry ({e}); delete the cache folder") from None


def collate(batch):
    """Lists of images and targets (torchvision detectors take lists)."""
    images, targets = zip(*batch)
    return list(images), list(targets)


__all__ = ["Sample", "SceneFolderSource", "CocoSource", "Augment", "SegmentationDataset", "collate",
           "scene_class_names", "object_set_class_names", "masks_to_boxes", "resize_sample", "resize_depth"]
