"""Object sets: meshes/objects.yaml (written by scripts/make_object_meshes.py).

Named classes, each with `train` and `test` instances, plus pybullet_data's `random_urdfs`
as a class-less set (label 'object'): 000-499 train, 500-999 the "unseen" split.

Splits accepted by `ObjectSet.instances(split)`:
    train         train instances of the named classes
    test          test instances of the named classes (no network trains on them)
    unseen        random_urdfs 500-999 (label 'object'; never train on these)
    random_train  random_urdfs 000-499 (label 'object')
Several can be joined with '+', e.g. 'train+random_train'.

`sim.object_set` is one objects.yaml or a list of them drawn together (`ObjectSets`): each entry
a path, or a mapping `{file: PATH, weight: W, classes: {THEIR_CLASS: OUR_CLASS, "*": CLASS}}`.
Each object of a scene first draws its set, with probability proportional to the weights of the
sets that hold instances of the split, then an instance of it as `ObjectSet.sample` does. The
class map renames a set's classes (to the network's, or to the generic `object`); "*" renames
every class it does not name; unnamed classes keep their names. The name used is what
objects.json's "class" holds, with the set's own name in "source_class" where they differ.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import pybullet_data

from ..config import read_yaml_file
from ..errors import InputError
from ..io import MAX_MESH_BYTES, MESHES_DIR, check_file, object_set_path

SPLITS = ("train", "test", "unseen", "random_train")
MAX_OBJECT_SETS = 64  # sets drawn together: each is read and checked, meshes and all


@dataclass(frozen=True)
class ObjectSpec:
    """One object instance.

    label: class name ('object' for random_urdfs).  visual/collision: absolute mesh paths.
    scale: uniform factor from the mesh file's units to metres.  mass: kg.
    mesh_ref: the mesh as written to objects.json (relative to meshes/ when it lies there,
    else absolute).
    """

    name: str
    label: str
    visual: Path
    collision: Path
    scale: float
    mass: float
    split: str
    source_label: str = ""  # the class its object set names, where a class map renamed it

    @property
    def mesh_ref(self) -> str:
        return mesh_ref(self.visual)


def mesh_ref(path: Path) -> str:
    """A mesh path as objects.json stores it (docs/FORMATS.md): relative to meshes/ if inside it, else absolute."""
    path = Path(path).resolve()
    try:
        return str(path.relative_to(MESHES_DIR))
    except ValueError:
        return str(path)


def resolve_mesh(ref: str) -> Path:
    """Inverse of `mesh_ref`: an objects.json 'mesh' entry to an absolute path."""
    p = Path(ref)
    return p if p.is_absolute() else MESHES_DIR / p


def _urdf_scale(urdf: Path) -> float:
    m = re.search(r'scale="([0-9.eE+-]+)', urdf.read_text())
    return float(m.group(1)) if m else 1.0


def _number(inst: dict, key: str, default: float, where: str, hi: float) -> float:
    v = inst.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= hi:
        raise InputError(f"{where}: field '{key}': expected a number in (0, {hi:g}], got {v!r}")
    return float(v)


def _instance(inst, label: str, root: Path, where: str) -> ObjectSpec:
    """One instance entry of an objects.yaml, checked: its name and meshes strings, scale and mass
    positive, each mesh a regular file under the mesh size limit (PyBullet and trimesh read them
    by name; a FIFO would hang them)."""
    if not isinstance(inst, dict) or not isinstance(inst.get("name"), str) or not isinstance(inst.get("visual"), str):
        raise InputError(f"{where}: expected a mapping with string fields 'name' and 'visual'")
    split = inst.get("split", "train")
    if split not in ("train", "test"):
        raise InputError(f"{where} ({inst['name']}): split must be train|test")
    meshes = []
    for key in ("visual", "collision"):
        ref = inst.get(key, inst["visual"])
        if not isinstance(ref, str):
            raise InputError(f"{where} ({inst['name']}): field '{key}': expected a mesh path")
        mesh = (root / ref).resolve()
        check_file(mesh, f"mesh ({where}, field '{key}')", MAX_MESH_BYTES)
        meshes.append(mesh)
    return ObjectSpec(inst["name"], label, meshes[0], meshes[1], _number(inst, "scale", 1.0, where, 1e3),
                      _number(inst, "mass", 0.1, where, 1e3), split)


class ObjectSet:
    """The object sets of one objects.yaml."""

    def __init__(self, path: str | Path | None = None) -> None:
        path = object_set_path(path)
        if not path.exists():
            raise InputError(f"{path}: object set not found (run scripts/make_object_meshes.py)")
        doc = read_yaml_file(path, "object set")  # bounded, no aliases, a mapping (mrgpd.config)
        if "classes" not in doc or not isinstance(doc["classes"], dict):
            raise InputError(f"{path}: missing field 'classes'")
        self.path = path
        root = path.parent
        self._named: list[ObjectSpec] = []
        for label, entry in doc["classes"].items():
            instances = entry.get("instances", []) if isinstance(entry, dict) else None
            if not isinstance(instances, list):
                raise InputError(f"{path}: class {label}: expected a mapping with a list 'instances'")
            for n, inst in enumerate(instances):
                self._named.append(_instance(inst, str(label), root, f"{path}: class {label} instance {n}"))
        self._random = doc.get("random_urdfs")

    @property
    def classes(self) -> list[str]:
        """Named class names in file order."""
        return list(dict.fromkeys(s.label for s in self._named))

    def _random_urdfs(self, lo: int, hi: int, split: str) -> list[ObjectSpec]:
        if not self._random:
            return []
        root = Path(pybullet_data.getDataPath()) / Path(self._random["root"]).name
        label = self._random.get("label", "object")
        out = []
        for i in range(lo, hi + 1):
            urdf = root / f"{i:03d}" / f"{i:03d}.urdf"
            obj = urdf.with_suffix(".obj")
            if obj.exists():
                out.append(ObjectSpec(f"random_{i:03d}", label, obj, obj, _urdf_scale(urdf), 0.1, split))
        return out

    @lru_cache(maxsize=16)
    def instances(self, split: str) -> tuple[ObjectSpec, ...]:
        """All instances of `split` (see the module docstring), in a fixed order; none is an error."""
        out = self.instances_or_none(split)
        if not out:
            raise InputError(f"split '{split}': no object instances in {self.path}")
        return out

    def instances_or_none(self, split: str) -> tuple[ObjectSpec, ...]:
        """`instances`, but a split this set holds nothing of gives (); an unknown split name is
        still an InputError."""
        out: list[ObjectSpec] = []
        for part in split.split("+"):
            if part in ("train", "test"):
                out += [s for s in self._named if s.split == part]
            elif part == "unseen":
                out += self._random_urdfs(*self._random["test"], "unseen") if self._random else []
            elif part == "random_train":
                out += self._random_urdfs(*self._random["train"], "random_train") if self._random else []
            else:
                raise InputError(f"split '{part}': expected one of {', '.join(SPLITS)} (joined with '+')")
        return tuple(out)

    def sample(self, split: str, k: int, rng: np.random.Generator) -> list[ObjectSpec]:
        """`k` instances of `split` drawn uniformly with replacement (a class first for named sets,
        so every class is equally likely whatever its instance count)."""
        pool = self.instances(split)
        labels = sorted({s.label for s in pool})
        by_label = {lab: [s for s in pool if s.label == lab] for lab in labels}
        out = []
        for _ in range(k):
            group = by_label[labels[int(rng.integers(len(labels)))]]
            out.append(group[int(rng.integers(len(group)))])
        return out


class ObjectSets:
    """Several object sets drawn together (config `sim.object_set` as a list; module docstring).
    The same interface as ObjectSet: `classes`, `instances(split)`, `sample(split, k, rng)`."""

    def __init__(self, entries: list) -> None:
        if not entries:
            raise InputError("sim.object_set: an empty list (give one objects.yaml or more)")
        if len(entries) > MAX_OBJECT_SETS:
            raise InputError(f"sim.object_set: {len(entries)} object sets, over the limit of {MAX_OBJECT_SETS}")
        self.sets: list[tuple[ObjectSet, float, dict]] = []
        for n, entry in enumerate(entries):
            where = f"sim.object_set[{n}]"
            if isinstance(entry, str):
                entry = {"file": entry}
            if not isinstance(entry, dict) or not isinstance(entry.get("file"), str) or \
                    not set(entry) <= {"file", "weight", "classes"}:
                raise InputError(f"{where}: expected a path, or a mapping with 'file' and optionally "
                                 f"'weight' and 'classes', got {entry!r}")
            weight = entry.get("weight", 1.0)
            if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not 0 < weight <= 1e6:
                raise InputError(f"{where}: field 'weight': expected a number in (0, 1e6], got {weight!r}")
            objects = ObjectSet(entry["file"])
            self.sets.append((objects, float(weight), _class_map(entry.get("classes"), objects, f"{where}: field 'classes'")))
        self.path = "+".join(str(s.path) for s, _, _ in self.sets)

    @property
    def classes(self) -> list[str]:
        """The class names objects of these sets get (after the class maps), in file order."""
        return list(dict.fromkeys(_renamed(label, m) for s, _, m in self.sets for label in s.classes))

    def _of_split(self, split: str) -> list[tuple[ObjectSet, float, dict]]:
        out = [entry for entry in self.sets if entry[0].instances_or_none(split)]
        if not out:
            raise InputError(f"split '{split}': no object instances in {self.path}")
        return out

    @lru_cache(maxsize=16)
    def instances(self, split: str) -> tuple[ObjectSpec, ...]:
        """All instances of `split` in every set, renamed by its class map, set after set."""
        return tuple(_renamed_spec(spec, m) for s, _, m in self._of_split(split) for spec in s.instances(split))

    def sample(self, split: str, k: int, rng: np.random.Generator) -> list[ObjectSpec]:
        """`k` instances of `split`: for each, a set drawn by weight, then one of its instances."""
        pool = self._of_split(split)
        p = np.array([w for _, w, _ in pool])
        out = []
        for _ in range(k):
            s, _, m = pool[int(rng.choice(len(pool), p=p / p.sum()))]
            out.append(_renamed_spec(s.sample(split, 1, rng)[0], m))
        return out


def _class_map(value, objects: ObjectSet, where: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict) or not all(isinstance(k, str) and isinstance(v, str) and v.strip()
                                              for k, v in value.items()):
        raise InputError(f"{where}: expected a mapping of class names to class names, got {value!r}")
    unknown = sorted(set(value) - set(objects.classes) - {"*"} - ({"object"} if objects._random else set()))
    if unknown:
        raise InputError(f"{where}: {', '.join(unknown)} names no class of {objects.path} "
                         f"(its classes: {', '.join(objects.classes)})")
    return dict(value)


def _renamed(label: str, class_map: dict) -> str:
    return class_map.get(label, class_map.get("*", label))


def _renamed_spec(spec: ObjectSpec, class_map: dict) -> ObjectSpec:
    label = _renamed(spec.label, class_map)
    return spec if label == spec.label else replace(spec, label=label, source_label=spec.label)


def load_object_set(spec: str | list = "") -> ObjectSet | ObjectSets:
    """The object set(s) of config `sim.object_set` (a path, or a list: ObjectSets), cached."""
    if isinstance(spec, (list, tuple)):
        return _load_sets(json.dumps(list(spec), sort_keys=True))
    return _load_set(spec)


@lru_cache(maxsize=4)
def _load_set(path: str) -> ObjectSet:
    return ObjectSet(path or None)


@lru_cache(maxsize=4)
def _load_sets(entries_json: str) -> ObjectSets:
    return ObjectSets(json.loads(entries_json))

