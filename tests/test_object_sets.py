"""Several object sets drawn together (issue 34): `sim.object_set` as a list, with weights and
class maps; scenes recorded with them name their meshes in the sets' folders, which reading
the scene accepts only where the config names those sets."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from mrgpd import io
from mrgpd.cli import main
from mrgpd.config import load_config
from mrgpd.errors import InputError
from mrgpd.sim.objects import ObjectSet, ObjectSets, load_object_set

OURS = "meshes/objects.yaml"


def _household(tmp_path: Path) -> Path:
    """An object set outside the repository: two classes, a box and a cylinder per split."""
    root = tmp_path / "household"
    root.mkdir()
    lines = ["classes:"]
    for label, mesh in (("carton", trimesh.creation.box((0.05, 0.04, 0.07))),
                        ("jar", trimesh.creation.cylinder(0.025, 0.06))):
        lines.append(f"  {label}:\n    instances:")
        for split in ("train", "test"):
            mesh.export(root / f"{label}_{split}.obj")
            lines.append(f"      - name: {label}_{split}\n        visual: {label}_{split}.obj\n"
                         f"        mass: 0.1\n        split: {split}")
    (root / "objects.yaml").write_text("\n".join(lines) + "\n")
    return root / "objects.yaml"


def test_one_path_is_the_one_set_as_before():
    assert isinstance(load_object_set(OURS), ObjectSet) and isinstance(load_object_set(""), ObjectSet)


def test_weights_share_the_draws_and_class_maps_rename(tmp_path):
    house = _household(tmp_path)
    sets = load_object_set([OURS, {"file": str(house), "weight": 3, "classes": {"jar": "bottle", "*": "object"}}])
    assert isinstance(sets, ObjectSets)
    assert sets.classes == ObjectSet(OURS).classes + ["object"]  # jar -> our bottle, carton -> object
    drawn = sets.sample("test", 2000, np.random.default_rng(0))
    from_house = np.array([str(s.visual).startswith(str(house.parent)) for s in drawn])
    assert abs(from_house.mean() - 0.75) < 0.03  # weight 3 against 1
    renamed = {(s.name, s.label, s.source_label) for s in drawn if str(s.visual).startswith(str(house.parent))}
    assert renamed == {("carton_test", "object", "carton"), ("jar_test", "bottle", "jar")}
    assert {s.source_label for s in drawn if not str(s.visual).startswith(str(house.parent))} == {""}
    again = sets.sample("test", 2000, np.random.default_rng(0))
    assert [s.name for s in again] == [s.name for s in drawn]  # the seed decides
    # A split only one set has (random_urdfs: ours) draws from that set alone.
    assert {s.label for s in sets.sample("unseen", 50, np.random.default_rng(1))} == {"object"}
    assert len(sets.instances("test")) == len(ObjectSet(OURS).instances("test")) + 2


@pytest.mark.parametrize("entry, needle", [
    ([], "empty list"),
    ([{"file": OURS, "weight": 0}], "'weight'"),
    ([{"file": OURS, "weight": True}], "'weight'"),
    ([{"file": OURS, "extra": 1}], "sim.object_set[0]"),
    ([3], "sim.object_set[0]"),
    ([{"file": OURS, "classes": {"teacup": "mug"}}], "teacup names no class"),
    ([{"file": OURS, "classes": {"mug": ""}}], "'classes'"),
    ([{"file": "none/objects.yaml"}], "not found"),
    ([OURS] * 65, "over the limit of 64"),
])
def test_bad_entries_are_one_line_errors(entry, needle):
    with pytest.raises(InputError) as e:
        ObjectSets(entry)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_config_takes_a_path_or_a_list():
    cfg = load_config(None, ["sim.object_set=[meshes/objects.yaml, {file: x.yaml, weight: 2}]"])
    assert cfg.sim.object_set == ["meshes/objects.yaml", {"file": "x.yaml", "weight": 2}]
    with pytest.raises(InputError, match="sim.object_set: expected a string or a list"):
        load_config(None, ["sim.object_set=3"])


def test_recorded_scenes_name_the_renamed_class_and_read_back_with_their_sets(tmp_path, capsys):
    house = _household(tmp_path)
    spec = f"sim.object_set=[{OURS}, {{file: {house}, weight: 100, classes: {{carton: box}}}}]"
    out = tmp_path / "scenes"
    assert main(["record", "--out", str(out), "--scenes", "1", "--scene-type", "packed", "--objects", "3",
                 "--seed", "3", "--split", "test", "--set", spec]) == 0
    objects = json.loads((out / "scene_00000" / "objects.json").read_text())
    cartons = [o for o in objects if o.get("source_class") == "carton"]
    assert cartons and all(o["class"] == "box" for o in cartons)
    assert all(("source_class" in o) == ("household/carton" in o["mesh"]) for o in objects)  # jar keeps its name
    # Read with the sets configured: the meshes outside the dataset are the sets' own.
    frame = io.read_scene(out / "scene_00000", object_sets=io.object_set_folders(load_config(None, [spec]).sim.object_set))
    assert any(o.source_label == "carton" for o in frame.objects)
    # Without them, a scene naming meshes elsewhere is refused, saying where they may lie.
    with pytest.raises(InputError, match="sim.object_set"):
        io.read_scene(out / "scene_00000")
    # Segmentation training reads the same scenes with the configured sets (and names them without).
    from mrgpd.segmentation.datasets import SceneFolderSource
    names = ["box", "jar", "object"]
    sample = SceneFolderSource(out, names, io.object_set_folders(load_config(None, [spec]).sim.object_set)).load(0)
    assert len(sample.labels) == len(objects)
    with pytest.raises(InputError, match="sim.object_set"):
        SceneFolderSource(out, names).load(0)


def test_objects_wider_than_the_hand_on_every_side_are_named(tmp_path):
    """A 9 x 10 x 12 cm carton fits the Panda's 8 cm opening on no side, a 5 x 4 x 7 cm one does,
    and a 12 cm bowl-like cup (a thin wall) does by its rim; object_at names what lies at a point."""
    from mrgpd.config import with_values, Config
    from mrgpd.sim import World
    from mrgpd.sim.world import fits_hand

    root = tmp_path / "cartons"
    root.mkdir()
    for name, extents in (("big", (0.09, 0.10, 0.12)), ("small", (0.05, 0.04, 0.07))):
        trimesh.creation.box(extents).export(root / f"{name}.obj")
    (root / "objects.yaml").write_text("classes:\n  carton:\n    instances:\n"
                                       "      - {name: big, visual: big.obj, split: test}\n"
                                       "      - {name: small, visual: small.obj, split: test}\n")
    assert not fits_hand(str(root / "big.obj"), 1.0, 0.08) and fits_hand(str(root / "big.obj"), 1.0, 0.095)
    assert fits_hand(str(root / "small.obj"), 1.0, 0.08) and not fits_hand(str(root / "small.obj"), 2.0, 0.079)
    cup = trimesh.creation.annulus(r_min=0.055, r_max=0.06, height=0.08)  # 12 cm across, 5 mm wall
    cup.export(root / "cup.obj")
    assert fits_hand(str(root / "cup.obj"), 1.0, 0.08)
    trimesh.creation.cylinder(0.06, 0.09).export(root / "drum.obj")  # about as big, solid
    assert not fits_hand(str(root / "drum.obj"), 1.0, 0.08)
    cfg = with_values(Config(), {"sim.object_set": str(root / "objects.yaml")})
    world = World(cfg, seed=0)
    try:
        specs = list(ObjectSet(root / "objects.yaml").instances("test"))
        objects = world.reset_scene("packed", specs=specs)
        ids = {o.mesh.rsplit("/", 1)[-1]: o.instance_id for o in objects}
        assert world.unfit_objects() == [ids["big.obj"]]
        for o in objects:
            assert world.object_at(o.T_world_object[:3, 3]) == o.instance_id
        assert world.object_at(np.array([5.0, 5.0, 1.0])) == 0
    finally:
        world.close()
