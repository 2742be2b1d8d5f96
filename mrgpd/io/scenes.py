"""Recorded scene folders (docs/FORMATS.md, "Recorded scene"): read, write, list; objects.json
and where its meshes may lie; colour, depth and camera files given one by one."""
from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..geometry import finite_number
from ..types import ObjectInfo, RGBDFrame
from .camera import _matrix, parse_camera, parse_intrinsics, parse_table_height
from .depth import DEPTH_NAMES, decode_depth, read_depth_file
from .files import MAX_MESH_BYTES, atomic_write_bytes, check_file, read_json
from .images import _encode_png, _read_image


def read_rgbd_files(color: str | Path, depth: str | Path, intrinsics: str | Path,
                    depth_scale: float | None = None, max_pixels: int | None = None) -> RGBDFrame:
    """An `RGBDFrame` from a colour image, a depth file (`read_depth_file`) and an intrinsics
    file (`parse_intrinsics`), without a scene folder. `depth_scale`: units per metre of a
    16-bit depth, overriding the intrinsics file's."""
    color, depth, intrinsics = Path(color), Path(depth), Path(intrinsics)
    camera = parse_intrinsics(read_json(intrinsics), str(intrinsics), depth_scale)
    bgr = _read_image(color, cv2.IMREAD_UNCHANGED, max_pixels)
    depth_raw = read_depth_file(depth, max_pixels)
    names = {"color": str(color), "depth": str(depth), "camera": str(intrinsics), "instances": "", "scene": str(color)}
    return build_frame(bgr, depth_raw, camera, names, name=color.stem)


def scene_depth_path(root: Path) -> Path:
    """The depth file of a scene folder: the first of DEPTH_NAMES there (depth.png if none is)."""
    for name in DEPTH_NAMES:
        if (root / name).exists():
            return root / name
    return root / DEPTH_NAMES[0]


def parse_objects(data, source: str) -> list[ObjectInfo]:
    if not isinstance(data, list):
        raise InputError(f"{source}: expected a JSON list of objects")
    objects = []
    for i, o in enumerate(data):
        where = f"{source}: objects[{i}]"
        if not isinstance(o, dict):
            raise InputError(f"{where}: expected an object")
        for key in ("instance_id", "class", "mesh", "scale", "T_world_object"):
            if key not in o:
                raise InputError(f"{where}: missing field '{key}'")
        iid = o["instance_id"]
        if isinstance(iid, bool) or not isinstance(iid, int) or iid <= 0:
            raise InputError(f"{where}: field 'instance_id' must be a positive integer, got {iid!r}")
        scale = finite_number(o["scale"], f"{where}: field 'scale'", positive=True)
        T = _matrix(o["T_world_object"], f"{where}: field 'T_world_object'")
        source = o.get("source_class")
        if source is not None and not isinstance(source, str):
            raise InputError(f"{where}: field 'source_class' must be a string, got {source!r}")
        objects.append(ObjectInfo(iid, str(o["class"]), str(o["mesh"]), scale, T, source))
    ids = [o.instance_id for o in objects]
    if len(set(ids)) != len(ids):
        raise InputError(f"{source}: duplicate instance_id values")
    return objects


# Where objects.json's meshes may lie: relative entries name files in the repository's meshes/
# (the one definition; mrgpd.sim.objects reads it from here); absolute ones what `mrgpd record`
# writes, pybullet_data's random_urdfs, or files in the dataset's own folder.
MESHES_DIR = Path(__file__).resolve().parents[2] / "meshes"


def mesh_roots(dataset: Path, object_sets=()) -> list[Path]:
    """The folders an objects.json of a scene in `dataset` may name meshes in: the dataset's,
    meshes/, pybullet_data's and, for scenes recorded with other object sets, the folders of the
    sets the user's config names (`object_set_folders`)."""
    import pybullet_data  # lazy: for its path only, and only where a scene names meshes

    return [Path(dataset), MESHES_DIR, Path(pybullet_data.getDataPath()), *object_sets]


def object_set_path(ref: str | Path | None) -> Path:
    """The objects.yaml a `sim.object_set` entry names: meshes/objects.yaml when empty, a relative
    path from the repository root."""
    path = Path(ref) if ref else MESHES_DIR / "objects.yaml"
    return path if path.is_absolute() else MESHES_DIR.parent / path


def object_set_folders(object_set) -> list[Path]:
    """The folders of the objects.yaml files that config `sim.object_set` names (a path, or a list
    of paths and {file: ...} mappings; relative ones from the repository root, as
    mrgpd.sim.objects reads them): the meshes of scenes recorded with them lie there. Entries
    that are neither are left to mrgpd.sim.objects' own message."""
    entries = object_set if isinstance(object_set, (list, tuple)) else [object_set]
    files = [e.get("file") if isinstance(e, dict) else e for e in entries]
    return [object_set_path(f).parent for f in files if isinstance(f, str) and f]


def check_mesh_paths(objects: list[ObjectInfo], dataset: Path, source: str, object_sets=()) -> None:
    """Refuse (one-line InputError naming `source` and the object) a `mesh` that resolves,
    symbolic links followed, outside `mesh_roots(dataset, object_sets)`, or names something
    other than a regular file: evaluation reads it later. A missing mesh is left to what needs it."""
    if not objects:
        return
    roots = mesh_roots(dataset, object_sets)
    for i, o in enumerate(objects):
        ref = Path(o.mesh)
        path = ref if ref.is_absolute() else MESHES_DIR / ref
        where = f"{source}: objects[{i}]: field 'mesh' {o.mesh!r}"
        try:
            real = Path(os.path.realpath(path))
        except OSError:
            raise InputError(f"{where}: not a usable path") from None
        if not any(real.is_relative_to(os.path.realpath(r)) for r in roots):
            raise InputError(f"{where}: lies outside the dataset folder {dataset}, meshes/, pybullet_data "
                             "and the folders of the configured sim.object_set "
                             "(refused: a scene names meshes only there)")
        if os.path.lexists(real):  # a missing mesh is left to what needs it
            check_file(real, f"mesh ({where})", MAX_MESH_BYTES)


def _decode_color(bgr: np.ndarray, source: str) -> np.ndarray:
    if bgr.dtype != np.uint8:
        raise InputError(f"{source}: colour must be 8-bit, got {bgr.dtype}")
    if bgr.ndim == 2:
        bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
    elif bgr.shape[2] == 4:
        bgr = cv2.cvtColor(bgr, cv2.COLOR_BGRA2BGR)
    return np.ascontiguousarray(bgr[:, :, ::-1])


def build_frame(bgr: np.ndarray, depth_raw: np.ndarray, camera: dict, names: dict[str, str],
                instances: np.ndarray | None = None, objects: list[ObjectInfo] | None = None,
                name: str = "") -> RGBDFrame:
    """Validate decoded images + camera.json content into an `RGBDFrame`.

    `names` maps 'color', 'depth', 'camera', 'instances', 'scene' to what error messages call them
    (file paths for a scene folder, request fields for the service).
    """
    intr, depth_scale, T_world_camera = parse_camera(camera, names["camera"])
    table_height = parse_table_height(camera, names["camera"], T_world_camera is not None)
    color = _decode_color(bgr, names["color"])
    depth_m = decode_depth(depth_raw, depth_scale, names["depth"])
    world_from_support = T_world_camera is None
    if color.shape[:2] != depth_m.shape:
        raise InputError(f"{names['scene']}: colour is {color.shape[1]}x{color.shape[0]} but depth is "
                         f"{depth_m.shape[1]}x{depth_m.shape[0]}")
    if (intr.width, intr.height) != (depth_m.shape[1], depth_m.shape[0]):
        raise InputError(f"{names['camera']}: width x height {intr.width}x{intr.height} does not match the "
                         f"{depth_m.shape[1]}x{depth_m.shape[0]} images")
    if instances is not None:
        if instances.dtype not in (np.uint16, np.uint8) or instances.ndim != 2:
            raise InputError(f"{names['instances']}: expected a single-channel 16-bit instance-id PNG")
        if instances.shape != depth_m.shape:
            raise InputError(f"{names['instances']}: size {instances.shape[1]}x{instances.shape[0]} differs "
                             "from the depth image")
        instances = instances.astype(np.uint16)
        if objects:
            known = {o.instance_id for o in objects}
            unknown = sorted(set(np.unique(instances).tolist()) - known - {0})
            if unknown:
                raise InputError(f"{names['instances']}: instance ids {unknown} have no entry in objects.json")
    if world_from_support:
        # Made from the support plane by the pipeline (support_plane.frame_in_world): fitting a
        # plane is perception's work, not a reader's.
        T_world_camera = None
    return RGBDFrame(color, depth_m, intr, T_world_camera, instances, objects or [], name=name,
                     world_from_support=world_from_support, table_height=table_height)


def read_configured_scene(path: str | Path, cfg) -> RGBDFrame:
    """`read_scene` as config `cfg` (a mrgpd.config.Config) allows it: images of at most
    runtime.max_image_pixels, meshes in the folders of sim.object_set too."""
    return read_scene(path, cfg.runtime.max_image_pixels, object_set_folders(cfg.sim.object_set))


def read_scene(path: str | Path, max_pixels: int | None = None, object_sets=()) -> RGBDFrame:
    """Read a recorded scene folder (docs/FORMATS.md) into an `RGBDFrame`.

    Each image may hold at most `max_pixels` pixels (default runtime.max_image_pixels), checked
    from its PNG header before it is decoded. `object_sets`: further folders objects.json may
    name meshes in (`object_set_folders(cfg.sim.object_set)`)."""
    root = Path(path)
    if not root.exists():
        raise InputError(f"{root}: scene folder not found")
    if not root.is_dir():
        raise InputError(f"{root}: expected a scene folder (color.png, depth.png, camera.json)")
    cam_path, color_path, depth_path = root / "camera.json", root / "color.png", scene_depth_path(root)
    inst_path, obj_path = root / "instances.png", root / "objects.json"
    camera = read_json(cam_path)
    bgr = _read_image(color_path, cv2.IMREAD_UNCHANGED, max_pixels)
    depth_raw = read_depth_file(depth_path, max_pixels)
    instances = _read_image(inst_path, cv2.IMREAD_UNCHANGED, max_pixels) if inst_path.exists() else None
    objects = parse_objects(read_json(obj_path), str(obj_path)) if obj_path.exists() else []
    check_mesh_paths(objects, root.parent, str(obj_path), object_sets)
    names = {"color": str(color_path), "depth": str(depth_path), "camera": str(cam_path),
             "instances": str(inst_path), "scene": str(root)}
    return build_frame(bgr, depth_raw, camera, names, instances, objects, name=root.name)


def write_scene(path: str | Path, frame: RGBDFrame, depth_scale: float = 1000.0) -> Path:
    """Write `frame` as a scene folder (docs/FORMATS.md); each file written atomically."""
    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    if frame.color.shape[:2] != frame.depth_m.shape:
        raise InputError(f"{root}: colour {frame.color.shape[:2]} and depth {frame.depth_m.shape} sizes differ")
    depth = np.nan_to_num(np.asarray(frame.depth_m, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    depth_raw = np.clip(np.round(depth * depth_scale), 0, 65535).astype(np.uint16)
    atomic_write_bytes(root / "color.png", _encode_png(np.ascontiguousarray(frame.color[:, :, ::-1]), root / "color.png"))
    atomic_write_bytes(root / "depth.png", _encode_png(depth_raw, root / "depth.png"))
    cam = dict(frame.intrinsics.to_dict(), depth_scale=float(depth_scale),
               T_world_camera=np.asarray(frame.T_world_camera).tolist())
    if frame.table_height is not None:
        cam["table_height"] = float(frame.table_height)
    atomic_write_bytes(root / "camera.json", json.dumps(cam, indent=1).encode())
    if frame.instances is not None:
        atomic_write_bytes(root / "instances.png",
                            _encode_png(np.asarray(frame.instances, dtype=np.uint16), root / "instances.png"))
    if frame.objects:
        atomic_write_bytes(root / "objects.json", json.dumps([o.to_dict() for o in frame.objects], indent=1).encode())
    return root


def list_scenes(dataset: str | Path) -> list[Path]:
    """Scene folders (those holding camera.json) in a dataset folder, sorted by name."""
    root = Path(dataset)
    if not root.is_dir():
        raise InputError(f"{root}: dataset folder not found")
    if (root / "camera.json").exists():
        return [root]
    # Hidden folders are scenes still being written (record's .scene_NNNNN.partial).
    scenes = sorted(p for p in root.iterdir() if not p.name.startswith(".") and (p / "camera.json").exists())
    if not scenes:
        raise InputError(f"{root}: no scene folders (with camera.json) inside")
    return scenes
