"""The PyBullet simulator: object sets, the World (table, scenes, camera), the hand and grasp trials.

Importing this package does not start PyBullet; `World(cfg, seed)` does.
"""
from . import bullet_output  # noqa: F401 (first: PyBullet loads with its banner filtered)
from .execution import execute_grasp, top_down_grasp
from .objects import ObjectSet, ObjectSpec, load_object_set, mesh_ref, resolve_mesh
from .world import SCENE_TYPES, World

__all__ = ["World", "SCENE_TYPES", "ObjectSet", "ObjectSpec", "load_object_set", "mesh_ref", "resolve_mesh",
           "execute_grasp", "top_down_grasp"]
