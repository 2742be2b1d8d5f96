"""Recorded scenes from the simulator (CONTRACTS section 2) with full ground truth.

Scene i of a recording comes from its own seed, `scene_seed(seed, i)`, so any one scene can be
regenerated alone: `World(cfg, scene_seed(seed, i)).reset_scene(...)` then `render()`.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from ..config import Config
from ..errors import InputError
from ..io import write_scene
from ..progress import progress_bar
from .world import SCENE_TYPES, World


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene `index` of a recording with base `seed` (independent streams per scene)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def render_scene(world: World, seed: int, index: int, scene_type: str, num_objects: int, split: str):
    """Scene `index` of a recording with base `seed`, rendered on `world` (reset with the scene's own
    seed, so the frame does not depend on what the world held before)."""
    world.rng = np.random.default_rng(scene_seed(seed, index))
    world.reset_scene(scene_type, num_objects, split)
    return world.render()


def record_scenes(out_dir: str | Path, num_scenes: int, scene_type: str, num_objects: int, seed: int,
                  split: str, cfg: Config, progress: bool = True, frames=None) -> list[Path]:
    """Write `num_scenes` scene folders `out_dir/scene_00000`, ... (color, depth, camera,
    instances.png, objects.json, plus sim.json with the scene's seed and settings).
    One World is reused; each scene resets it with its own seed. `frames`, when given, yields
    (index, frame) pairs of `render_scene` made elsewhere (Ray actors), in any order, instead.
    Returns the folders in index order."""
    if num_scenes < 0:
        raise InputError(f"--scenes {num_scenes}: must be >= 0")
    if scene_type not in SCENE_TYPES:
        raise InputError(f"--scene-type '{scene_type}': expected pile or packed")
    if num_objects < 1:
        raise InputError(f"--objects {num_objects}: must be >= 1")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    world = World(cfg, 0)
    try:
        world.object_set.instances(split)  # a bad split fails before any work
        bar = progress_bar(num_scenes, "record", "scene", enabled=progress)
        if frames is None:
            frames = ((i, render_scene(world, seed, i, scene_type, num_objects, split)) for i in range(num_scenes))
        for i, frame in frames:
            s = scene_seed(seed, i)
            path = write_scene(out / f"scene_{i:05d}", frame, cfg.camera.depth_scale)
            (path / "sim.json").write_text(json.dumps({
                "seed": s, "base_seed": int(seed), "index": i, "scene_type": scene_type,
                "num_objects": num_objects, "split": split, "noise": cfg.camera.noise}, indent=1))
            paths.append(path)
            bar.update(1)
        bar.close()
    finally:
        world.close()
    return sorted(paths)
