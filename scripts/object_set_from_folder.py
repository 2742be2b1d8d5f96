"""Write an object-set YAML (the format of meshes/objects.yaml) for a folder of URDFs or meshes.

    .venv/bin/python scripts/object_set_from_folder.py FOLDER --out SET.yaml [--split test]
        [--label-from name|parent] [--scale 1.0] [--mass 0.1]
    mrgpd sim-trials --protocol giga --set sim.object_set=SET.yaml --split test ...

What it reads, anywhere under FOLDER:
  - URDFs (VGN/GIGA's data/urdfs/packed/test and pile/test: NAME.urdf beside its meshes): one
    object each, named after the file; the first link's visual and collision meshes (paths
    relative to the URDF; `package://` is stripped), its uniform `scale` and its inertial mass.
  - Meshes no URDF refers to (.obj, .stl): one object per mesh, named after the file, or, for a
    generic file name (textured, nontextured, model, mesh, ...), after the nearest folder that
    is not a YCB variant folder (google_16k, poisson, tsdf, ...): YCB's
    003_cracker_box/google_16k/textured.obj is the object 003_cracker_box. When one object has
    several meshes, google_16k before google_64k/512k, poisson, tsdf, and .obj before .stl.
Meshes must be in metres after `scale` (YCB's are; GIGA's 'google' sets are scaled by 0.7 in
its simulation: pass --scale 0.7 for those). Each object becomes its own class by default
(`--label-from name`), so that the simulator's class-then-instance draw is uniform over the
objects, as GIGA's draw over its URDFs; `--label-from parent` takes the object's folder name.
Paths in the YAML are relative to it. Nothing read runs code: URDFs are parsed as XML, meshes
loaded as geometry. Exit 2 with a one-line message naming the culprit on bad input.
"""
from __future__ import annotations

import argparse
import os
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import yaml

MESH_SUFFIXES = (".obj", ".stl")   # what PyBullet's createCollisionShape and trimesh both load
GENERIC_STEMS = {"textured", "nontextured", "model", "mesh", "model_normalized", "visual", "collision"}
VARIANT_DIRS = ["google_16k", "google_64k", "google_512k", "poisson", "tsdf", "meshes", "models"]


class ConvertError(Exception):
    pass


def _mesh_ref(geometry, urdf: Path, where: str) -> tuple[Path, float] | None:
    mesh = geometry.find("mesh") if geometry is not None else None
    if mesh is None:
        return None
    name = mesh.get("filename", "")
    if not name:
        raise ConvertError(f"{urdf}: {where} mesh without a filename")
    name = name.split("://", 1)[1] if "://" in name else name
    path = (urdf.parent / name).resolve()
    scale_text = (mesh.get("scale") or "1 1 1").split()
    try:
        scale = [float(v) for v in scale_text]
    except ValueError:
        raise ConvertError(f"{urdf}: {where} mesh scale {mesh.get('scale')!r} is not numbers") from None
    if len(scale) == 1:
        scale *= 3
    if len(scale) != 3 or max(scale) - min(scale) > 1e-9 or scale[0] <= 0:
        raise ConvertError(f"{urdf}: {where} mesh scale {mesh.get('scale')!r}: only a positive uniform scale is supported")
    if path.suffix.lower() not in MESH_SUFFIXES or not path.is_file():
        raise ConvertError(f"{urdf}: {where} mesh {path} is not an existing {'/'.join(MESH_SUFFIXES)} file")
    return path, scale[0]


def read_urdf(urdf: Path) -> dict:
    """{name, visual, collision, scale, mass} of a single-object URDF (its first link)."""
    try:
        root = ET.parse(urdf).getroot()
    except ET.ParseError as e:
        raise ConvertError(f"{urdf}: not valid XML ({e})") from None
    link = root.find("link")
    if root.tag != "robot" or link is None:
        raise ConvertError(f"{urdf}: expected a <robot> with a <link>")
    visual = _mesh_ref(link.find("visual/geometry"), urdf, "visual")
    collision = _mesh_ref(link.find("collision/geometry"), urdf, "collision")
    if visual is None and collision is None:
        raise ConvertError(f"{urdf}: its first link has no mesh geometry")
    visual = visual or collision
    collision = collision or visual
    if abs(visual[1] - collision[1]) > 1e-9:
        raise ConvertError(f"{urdf}: visual and collision mesh scales differ")
    mass_el = link.find("inertial/mass")
    mass = None
    if mass_el is not None:
        try:
            mass = float(mass_el.get("value", ""))
        except ValueError:
            raise ConvertError(f"{urdf}: inertial mass {mass_el.get('value')!r} is not a number") from None
        if mass <= 0:
            raise ConvertError(f"{urdf}: inertial mass must be positive, got {mass}")
    return {"name": urdf.stem, "visual": visual[0], "collision": collision[0], "scale": visual[1], "mass": mass,
            "parent": urdf.parent.name}


def _object_of_mesh(mesh: Path, folder: Path) -> tuple[str, str]:
    """(object name, parent folder name) of a loose mesh."""
    if mesh.stem.lower() not in GENERIC_STEMS:
        return mesh.stem, mesh.parent.name
    d = mesh.parent
    while d != folder and d.name in VARIANT_DIRS:
        d = d.parent
    return d.name, d.parent.name


def _rank(mesh: Path) -> tuple[int, int]:
    parts = set(mesh.parts)
    variant = next((i for i, v in enumerate(VARIANT_DIRS) if v in parts), len(VARIANT_DIRS))
    return variant, MESH_SUFFIXES.index(mesh.suffix.lower())


def find_objects(folder: Path) -> list[dict]:
    """The objects under `folder`, sorted by name (see the module docstring)."""
    urdfs = sorted(folder.rglob("*.urdf"))
    objects = [read_urdf(u) for u in urdfs]
    used = {o["visual"] for o in objects} | {o["collision"] for o in objects}
    loose: dict[str, list[tuple[Path, str]]] = {}
    for mesh in sorted(p for p in folder.rglob("*") if p.suffix.lower() in MESH_SUFFIXES and p.is_file()):
        if mesh.resolve() in used:
            continue
        name, parent = _object_of_mesh(mesh, folder)
        loose.setdefault(name, []).append((mesh.resolve(), parent))
    for name, meshes in loose.items():
        mesh, parent = min(meshes, key=lambda mp: _rank(mp[0]))
        objects.append({"name": name, "visual": mesh, "collision": mesh, "scale": 1.0, "mass": None, "parent": parent})
    names = [o["name"] for o in objects]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConvertError(f"{folder}: several objects named {dup[0]!r} (rename one, or convert the folders apart)")
    return sorted(objects, key=lambda o: o["name"])


def object_set(objects: list[dict], out: Path, split: str, label_from: str, scale: float, mass: float) -> dict:
    """The YAML document; mesh paths relative to `out`'s folder."""
    import trimesh

    base = out.resolve().parent
    classes: dict[str, dict] = {}
    for o in objects:
        s = o["scale"] * scale
        try:
            mesh = trimesh.load(o["collision"], force="mesh")
        except Exception as e:  # trimesh raises many kinds on a broken file
            raise ConvertError(f"{o['collision']}: not a readable mesh ({e})") from None
        if len(getattr(mesh, "vertices", ())) == 0:
            raise ConvertError(f"{o['collision']}: mesh has no vertices")
        label = o["name"] if label_from == "name" else o["parent"]
        classes.setdefault(label, {"instances": []})["instances"].append({
            "name": o["name"],
            "visual": os.path.relpath(o["visual"], base),
            "collision": os.path.relpath(o["collision"], base),
            "scale": float(s),
            "mass": float(o["mass"] if o["mass"] is not None else mass),
            "extents": [round(float(v) * s, 4) for v in mesh.extents],
            "split": split,
        })
    return {"version": 1, "classes": classes}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", type=Path, help="a folder of URDFs and/or meshes (searched recursively)")
    ap.add_argument("--out", type=Path, required=True, help="the object-set YAML to write")
    ap.add_argument("--split", choices=("train", "test"), default="test")
    ap.add_argument("--label-from", choices=("name", "parent"), default="name")
    ap.add_argument("--scale", type=float, default=1.0, help="extra uniform scale on every object (GIGA's google sets: 0.7)")
    ap.add_argument("--mass", type=float, default=0.1, help="kg, for objects whose URDF gives none")
    args = ap.parse_args(argv)
    try:
        if not args.folder.is_dir():
            raise ConvertError(f"{args.folder}: not a folder")
        if not (args.scale > 0 and args.mass > 0):
            raise ConvertError("--scale and --mass must be positive")
        objects = find_objects(args.folder)
        if not objects:
            raise ConvertError(f"{args.folder}: no URDF or {'/'.join(MESH_SUFFIXES)} mesh found")
        doc = object_set(objects, args.out, args.split, args.label_from, args.scale, args.mass)
    except ConvertError as e:
        print(f"object_set_from_folder: error: {e}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w") as f:
        f.write(f"# written by scripts/object_set_from_folder.py from {args.folder.name}/; paths relative to this file\n")
        yaml.safe_dump(doc, f, sort_keys=False)
    n = sum(len(c["instances"]) for c in doc["classes"].values())
    print(f"{args.out}: {n} objects in {len(doc['classes'])} classes, split {args.split}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
