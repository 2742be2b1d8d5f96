"""scripts/object_set_from_folder.py: a folder of URDFs or meshes to an object-set YAML."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from mrgpd.config import Config, with_values
from mrgpd.sim import World
from mrgpd.sim.objects import ObjectSet

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("object_set_from_folder", ROOT / "scripts" / "object_set_from_folder.py")
converter = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(converter)

_URDF = """<?xml version="1.0"?>
<robot name="{name}">
  <link name="base_link">
    <inertial><mass value="{mass}"/><inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>
    <visual><geometry><mesh filename="{name}_visual.obj" scale="{s} {s} {s}"/></geometry></visual>
    <collision><geometry><mesh filename="{name}_collision.obj" scale="{s} {s} {s}"/></geometry></collision>
  </link>
</robot>
"""


def _folder(tmp_path: Path) -> Path:
    """GIGA's packed/test layout (URDF + its meshes) beside YCB-style folders and a loose mesh."""
    root = tmp_path / "objects"
    test = root / "packed" / "test"
    test.mkdir(parents=True)
    for name, extents, mass, s in (("mug_a", (40, 40, 60), 0.2, 0.001), ("block_b", (0.03, 0.05, 0.04), 0.15, 1)):
        box = trimesh.creation.box(extents)
        box.export(test / f"{name}_visual.obj")
        box.export(test / f"{name}_collision.obj")
        (test / f"{name}.urdf").write_text(_URDF.format(name=name, mass=mass, s=s))
    for variant in ("google_16k", "poisson"):  # one YCB object with two meshes: google_16k is taken
        d = root / "ycb" / "003_cracker_box" / variant
        d.mkdir(parents=True)
        trimesh.creation.box((0.06, 0.16, 0.21) if variant == "google_16k" else (0.1, 0.1, 0.1)).export(d / "textured.obj")
    trimesh.creation.cylinder(0.03, 0.08).export(root / "can.stl")
    return root


def test_converts_urdf_and_ycb_folders_to_a_loadable_set(tmp_path):
    root = _folder(tmp_path)
    out = tmp_path / "sets" / "giga_like.yaml"
    assert converter.main([str(root), "--out", str(out)]) == 0
    s = ObjectSet(out)
    specs = {o.name: o for o in s.instances("test")}
    assert set(specs) == {"mug_a", "block_b", "003_cracker_box", "can"}
    assert s.classes == sorted(specs)  # each object its own class: a uniform draw over objects
    assert specs["mug_a"].scale == pytest.approx(0.001) and specs["mug_a"].mass == pytest.approx(0.2)
    assert specs["mug_a"].visual.name == "mug_a_visual.obj" and specs["mug_a"].collision.name == "mug_a_collision.obj"
    assert specs["003_cracker_box"].visual.parent.name == "google_16k"
    assert specs["can"].mass == pytest.approx(0.1) and specs["can"].visual.suffix == ".stl"
    assert all(o.visual.is_file() and o.collision.is_file() for o in specs.values())
    doc = yaml.safe_load(out.read_text())
    refs = [i[k] for c in doc["classes"].values() for i in c["instances"] for k in ("visual", "collision")]
    assert not any(Path(r).is_absolute() for r in refs)  # relative to the YAML: the set moves with its folder
    # the simulator places them
    cfg = with_values(Config(), {"sim.object_set": str(out)})
    with World(cfg, seed=0) as w:
        objects = w.reset_scene("packed", 3, "test")
        assert len(objects) >= 2
        extents = [np.ptp(w.object_mesh(o.instance_id).vertices, axis=0).max() for o in objects]
        assert all(0.03 < e < 0.3 for e in extents)  # metres, the URDF's mm scale applied


def test_label_from_parent_and_scale(tmp_path):
    root = _folder(tmp_path)
    out = tmp_path / "s.yaml"
    assert converter.main([str(root), "--out", str(out), "--label-from", "parent", "--scale", "0.7", "--split", "train"]) == 0
    s = ObjectSet(out)
    assert set(s.classes) == {"test", "ycb", "objects"}
    mug = next(o for o in s.instances("train") if o.name == "mug_a")
    assert mug.scale == pytest.approx(0.0007)


@pytest.mark.parametrize("breakage, match", [
    (lambda root: (root / "packed" / "test" / "mug_a.urdf").write_text("<robot><link"), "not valid XML"),
    (lambda root: (root / "packed" / "test" / "mug_a.urdf").write_text(
        _URDF.format(name="mug_a", mass=0.2, s=1).replace('scale="1 1 1"', 'scale="1 2 1"', 1)), "uniform scale"),
    (lambda root: (root / "packed" / "test" / "mug_a_visual.obj").unlink(), "mug_a_visual.obj"),
])
def test_bad_input_is_one_line_naming_the_culprit(tmp_path, capsys, breakage, match):
    root = _folder(tmp_path)
    breakage(root)
    assert converter.main([str(root), "--out", str(tmp_path / "s.yaml")]) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and "mug_a" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "s.yaml").exists()


def test_empty_or_missing_folder_is_an_error(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert converter.main([str(tmp_path / "empty"), "--out", str(tmp_path / "s.yaml")]) == 2
    assert converter.main([str(tmp_path / "nope"), "--out", str(tmp_path / "s.yaml")]) == 2
    assert "no URDF" in capsys.readouterr().err
