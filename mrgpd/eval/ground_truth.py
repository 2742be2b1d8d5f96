"""Ground-truth geometry of a recorded scene: the true meshes at their true poses.

Grasps are judged on this (antipodal and collision-free on the complete surfaces),
never on the partial view the planner saw.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..types import ObjectInfo


def mesh_in_world(info: ObjectInfo):
    """The object's mesh (trimesh), scaled to metres and placed at T_world_object."""
    import trimesh

    from ..sim.objects import resolve_mesh

    path = resolve_mesh(info.mesh)
    if not path.exists():
        raise InputError(f"objects.json: mesh '{info.mesh}' of instance {info.instance_id} not found ({path})")
    mesh = trimesh.load(str(path), force="mesh", process=False)
    mesh.apply_scale(info.scale)
    mesh.apply_transform(np.asarray(info.T_world_object))
    return mesh


@dataclass
class SurfaceSamples:
    """Dense samples of the true surfaces, world frame: points (N,3), outward normals (N,3),
    instance id (N,) of each (0 = table)."""

    points: np.ndarray
    normals: np.ndarray
    instance_ids: np.ndarray


def sample_surfaces(meshes: dict[int, object], rng: np.random.Generator, spacing: float = 0.002,
                    table_half_size: float = 0.25, table_spacing: float = 0.004) -> SurfaceSamples:
    """Sample each mesh at about one point per `spacing`^2 of area, plus the table plane z = 0
    as a grid (normal +z) over [-table_half_size, table_half_size]^2."""
    import trimesh

    pts, nrm, ids = [], [], []
    for iid, mesh in meshes.items():
        n = int(np.clip(mesh.area / spacing**2, 200, 60000))
        p, face = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
        pts.append(p)
        nrm.append(mesh.face_normals[face])
        ids.append(np.full(n, iid))
    g = np.arange(-table_half_size, table_half_size + 1e-9, table_spacing)
    xx, yy = np.meshgrid(g, g)
    table = np.c_[xx.ravel(), yy.ravel(), np.zeros(xx.size)]
    pts.append(table)
    nrm.append(np.tile([0.0, 0.0, 1.0], (len(table), 1)))
    ids.append(np.zeros(len(table), np.int64))
    return SurfaceSamples(np.concatenate(pts), np.concatenate(nrm), np.concatenate(ids).astype(np.int64))


def scene_ground_truth(objects: list[ObjectInfo], rng: np.random.Generator, spacing: float = 0.002) -> SurfaceSamples:
    """`sample_surfaces` of a recorded scene's objects.json."""
    if not objects:
        raise InputError("objects.json: the scene has no ground-truth objects to judge grasps against")
    return sample_surfaces({o.instance_id: mesh_in_world(o) for o in objects}, rng, spacing)
