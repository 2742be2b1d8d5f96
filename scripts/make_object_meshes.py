"""Generate the object sets under meshes/: procedural classes (trimesh) and pybullet_data models.

Writes meshes/objects/<class>/<instance>.obj (visual mesh, metres, upright with z up, origin at
the centre of the bounding box), <instance>_col.obj (VHACD convex decomposition) for concave
shapes, and meshes/objects.yaml describing classes, instances, scale, mass and train/test split.
Every instance is sized so that its narrow horizontal side (about 6 cm at most) fits the 8 cm
gripper. Deterministic: the sizes come from a fixed seed.

    .venv/bin/python scripts/make_object_meshes.py [--out meshes] [--seed 0]
"""
from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np
import pybullet
import pybullet_data
import trimesh
import yaml

# Instances per class and how many of them are held out as the test split.
NUM_INSTANCES = 6
NUM_TEST = 2
DENSITY = 400.0  # kg/m^3 of the solid volume, clipped to MASS_RANGE
MASS_RANGE = (0.03, 0.30)


def revolve(profile_rz: list[tuple[float, float]], sections: int = 24) -> trimesh.Trimesh:
    """Solid of revolution about z from a closed (r, z) polyline given bottom-centre to top-centre."""
    return trimesh.creation.revolve(np.asarray(profile_rz, dtype=np.float64), sections=sections)


def make_box(rng):
    narrow = rng.uniform(0.03, 0.055)
    return trimesh.creation.box(extents=[rng.uniform(narrow, 0.09), narrow, rng.uniform(0.04, 0.10)]), False


def make_cylinder(rng):
    return trimesh.creation.cylinder(radius=rng.uniform(0.018, 0.028), height=rng.uniform(0.05, 0.12),
                                     sections=24), False


def make_bottle(rng):
    r = rng.uniform(0.020, 0.028)
    h = rng.uniform(0.10, 0.13)
    neck = rng.uniform(0.010, 0.013)
    shoulder = h * rng.uniform(0.5, 0.6)
    # A straight neck at least as long as the fingers reach, so a top-down grasp holds the neck
    # rather than the sloping shoulder.
    neck_base = h - 0.045
    prof = [(0, 0), (r, 0), (r, shoulder), (neck, neck_base), (neck, h - 0.004), (neck + 0.002, h - 0.003),
            (neck + 0.002, h), (0, h)]
    return revolve(prof, 20), True


def make_mug(rng):
    r = rng.uniform(0.020, 0.027)
    h = rng.uniform(0.06, 0.09)
    t = 0.004
    prof = [(0, 0), (r, 0), (r, h), (r - t, h), (r - t, t), (0, t)]
    cup = revolve(prof, 24)
    # Handle: a half torus on the +x side, in the x-z plane.
    handle = trimesh.creation.torus(major_radius=rng.uniform(0.25, 0.32) * h, minor_radius=0.005, major_sections=16, minor_sections=6)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    verts = handle.vertices
    keep = verts[:, 0] >= -0.004
    # Fold the inner half of the torus into the cup wall so the handle only sticks out on +x.
    verts[~keep, 0] = -0.004
    handle.vertices = verts
    handle.apply_translation([r - 0.002, 0, h * 0.5])
    return trimesh.util.concatenate([cup, handle]), True


def make_bowl(rng):
    r = rng.uniform(0.026, 0.031)
    h = rng.uniform(0.025, 0.040)
    t = 0.004
    base = r * 0.6
    prof = [(0, 0), (base, 0), (r * 0.92, h * 0.6), (r, h), (r - t, h), (r * 0.92 - t, h * 0.6),
            (base - t, t), (0, t)]
    return revolve(prof, 24), True


def make_ball(rng):
    return trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.02, 0.028)), False


def make_bar(rng):
    return trimesh.creation.box(extents=[rng.uniform(0.10, 0.15), rng.uniform(0.022, 0.035),
                                         rng.uniform(0.015, 0.025)]), False


def make_prism(rng):
    # Hexagonal prism standing on a face: distinct from cylinder and box by its flat-sided outline.
    m = trimesh.creation.cylinder(radius=rng.uniform(0.02, 0.03), height=rng.uniform(0.04, 0.10), sections=6)
    return m, False


def decimate(mesh: trimesh.Trimesh, faces: int) -> trimesh.Trimesh:
    """Quadric decimation with Open3D (keeps the committed files small)."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces))
    m = m.simplify_quadric_decimation(target_number_of_triangles=faces)
    m.remove_degenerate_triangles()
    m.remove_unreferenced_vertices()
    return trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.triangles), process=True)


def pybullet_model(filename: str, up_axis: str, narrow: float, faces: int):
    """A pybullet_data mesh turned z-up and scaled so that its narrow horizontal side is `narrow`."""
    mesh = trimesh.load(os.path.join(pybullet_data.getDataPath(), filename), force="mesh")
    if up_axis == "y":
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    mesh = decimate(mesh, faces) if len(mesh.faces) > faces else mesh
    mesh.apply_scale(narrow / min(mesh.extents[:2]))
    return mesh


def make_duck(rng):
    narrow = rng.uniform(0.045, 0.058)
    m = pybullet_model("duck.obj", "y", narrow, 500)
    m.apply_scale([1.0, 1.0, rng.uniform(0.9, 1.05)])
    return m, True


def make_teddy(rng):
    narrow = rng.uniform(0.045, 0.055)
    m = pybullet_model("teddy2_VHACD_CHs.obj", "y", narrow, 600)
    return m, True


CLASSES = {
    "box": make_box, "cylinder": make_cylinder, "bottle": make_bottle, "mug": make_mug, "bowl": make_bowl,
    "ball": make_ball, "bar": make_bar, "prism": make_prism, "duck": make_duck, "teddy": make_teddy,
}


def vhacd(visual_path: Path, out_path: Path) -> None:
    """Convex decomposition for physics (PyBullet treats a mesh as its convex hull otherwise)."""
    with tempfile.TemporaryDirectory() as tmp:
        log = os.path.join(tmp, "vhacd.log")
        pybullet.vhacd(str(visual_path), str(out_path), log, resolution=100000, concavity=0.002,
                       maxNumVerticesPerCH=24, minVolumePerCH=0.0001, depth=4)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent.parent / "meshes"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    out = Path(args.out)
    rng = np.random.default_rng(args.seed)
    classes: dict = {}
    for cls, make in CLASSES.items():
        folder = out / "objects" / cls
        folder.mkdir(parents=True, exist_ok=True)
        instances = []
        for i in range(NUM_INSTANCES):
            mesh, concave = make(rng)
            mesh.apply_translation(-mesh.bounds.mean(axis=0))  # origin at the bounding-box centre
            name = f"{cls}_{i:02d}"
            vis = folder / f"{name}.obj"
            mesh.export(vis)
            col = vis
            if concave:
                col = folder / f"{name}_col.obj"
                vhacd(vis, col)
            hull_volume = mesh.convex_hull.volume
            volume = mesh.volume if mesh.is_volume else hull_volume
            mass = float(np.clip(DENSITY * abs(volume), *MASS_RANGE))
            instances.append({
                "name": name,
                "visual": str(vis.relative_to(out)),
                "collision": str(col.relative_to(out)),
                "scale": 1.0,
                "mass": round(mass, 4),
                "extents": [round(float(e), 4) for e in mesh.extents],
                "split": "test" if i >= NUM_INSTANCES - NUM_TEST else "train",
            })
            print(f"{name}: {len(mesh.faces)} faces, extents {np.round(mesh.extents, 3)}, mass {mass:.3f}"
                  f"{' (vhacd)' if concave else ''}")
        classes[cls] = {"instances": instances}
    doc = {
        "version": 1,
        "note": "generated by scripts/make_object_meshes.py; paths relative to meshes/, metres, z up",
        "classes": classes,
        # Class-less pybullet_data objects: label 'object'. 000-499 train, 500-999 the unseen split.
        "random_urdfs": {"label": "object", "root": "pybullet_data/random_urdfs",
                         "train": [0, 499], "test": [500, 999]},
    }
    with open(out / "objects.yaml", "w") as f:
        f.write("# " + doc.pop("note") + "\n")
        yaml.safe_dump(doc, f, sort_keys=False)
    print(f"wrote {out / 'objects.yaml'}")


if __name__ == "__main__":
    main()
