"""Recorded scenes from the simulator (docs/FORMATS.md, "Recorded scene") with full ground truth.

Scene i of a recording comes from its own seed, `scene_seed(seed, i)`, so any one scene can be
regenerated alone: `World(cfg, scene_seed(seed, i)).reset_scene(...)` then `render()`.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from ..config import Config
from ..errors import InputError
from ..io import atomic_write_text, write_scene
from ..progress import progress_bar
from .randomize import SceneRandomizer
from .world import SCENE_TYPES, World


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene `index` of a recording with base `seed` (independent streams per scene)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def render_scene(world: World, seed: int, index: int, scene_type: str, num_objects: int, split: str,
                 randomizer=None) -> tuple:
    """Scene `index` of a recording with base `seed`, rendered on `world` (reset with the scene's own
    seed, so the frame does not depend on what the world held before). With a `randomizer`
    (mrgpd.sim.randomize.SceneRandomizer), dressed and rendered with random looks and camera.
    Returns (RGBDFrame, what sim.json records beyond the scene's settings: the view's drawn depth
    scale (camera.noise gamma; 1.0 otherwise) and any randomised draws)."""
    s = scene_seed(seed, index)
    world.rng = np.random.default_rng(s)
    if randomizer is not None and randomizer.r.arrangement == "mixed":
        randomizer.reset_mixed(world, num_objects, split)
    else:
        world.reset_scene(scene_type, num_objects, split)
    if randomizer is None:
        frame = world.render()
        return frame, {"depth_noise_scale": world.last_depth_scale}
    frame, drawn = randomizer.render(world, s)
    return frame, {"render": drawn, "arrangement": randomizer.r.arrangement, "depth_noise_scale": world.last_depth_scale}


def _finished_scene(path: Path, settings: dict) -> bool:
    """True when `path` is a complete scene of this recording (its sim.json, written last, says
    so); a scene of other settings is an error, not something to overwrite silently."""
    sim = path / "sim.json"
    if not sim.is_file():
        return False
    try:
        old = json.loads(sim.read_text())
    except ValueError:
        return False
    diff = [k for k, v in settings.items() if old.get(k) != v]
    if diff:
        raise InputError(f"--resume: {path} was recorded with other settings ({', '.join(diff)} differ)")
    return True


def record_scenes(out_dir: str | Path, num_scenes: int, scene_type: str, num_objects: int, seed: int,
                  split: str, cfg: Config, progress: bool = True, resume: bool = False,
                  render_frames=None) -> list[Path]:
    """Write `num_scenes` scene folders `out_dir/scene_00000`, ... (color, depth, camera,
    instances.png, objects.json, plus sim.json with the scene's seed and settings).
    One World is reused; each scene resets it with its own seed. `render_frames(indices)`, when
    given, yields (index, frame) pairs of `render_scene` made elsewhere (Ray actors), in any
    order, instead. Returns the folders in index order.

    Each scene is written into a hidden `.scene_NNNNN.partial` folder and renamed when complete,
    so a killed run leaves only whole scenes; `resume=True` keeps the complete ones there."""
    if num_scenes < 0:
        raise InputError(f"--scenes {num_scenes}: must be >= 0")
    if scene_type not in SCENE_TYPES:
        raise InputError(f"--scene-type '{scene_type}': expected pile or packed")
    if num_objects < 1:
        raise InputError(f"--objects {num_objects}: must be >= 1")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    def settings(i: int) -> dict:
        return {"seed": scene_seed(seed, i), "base_seed": int(seed), "index": i, "scene_type": scene_type,
                "num_objects": num_objects, "split": split, "noise": cfg.camera.noise}

    paths = [out / f"scene_{i:05d}" for i in range(num_scenes)
             if resume and _finished_scene(out / f"scene_{i:05d}", settings(i))]
    todo = [i for i in range(num_scenes) if out / f"scene_{i:05d}" not in set(paths)]
    randomizer = None
    if cfg.render.randomize:  # domain-randomised looks and camera (mrgpd.sim.randomize)
        randomizer = SceneRandomizer(cfg)
    world = World(cfg, 0)
    frames = None
    try:
        world.object_set.instances(split)  # a bad split fails before any work
        bar = progress_bar(len(todo), "record", "scene", enabled=progress)
        if render_frames is None:
            frames = ((i, render_scene(world, seed, i, scene_type, num_objects, split, randomizer)) for i in todo)
        else:
            frames = render_frames(todo)
        for i, (frame, drawn) in frames:
            final = out / f"scene_{i:05d}"
            tmp = out / f".scene_{i:05d}.partial"
            shutil.rmtree(tmp, ignore_errors=True)
            write_scene(tmp, frame, cfg.camera.depth_scale)
            atomic_write_text(tmp / "sim.json", json.dumps({**settings(i), **drawn}, indent=1))
            if final.exists():
                shutil.rmtree(final)
            tmp.rename(final)
            paths.append(final)
            bar.update(1)
        bar.close()
    finally:
        if frames is not None:
            frames.close()  # a Ray session ends here, whatever happened
        world.close()
        if randomizer is not None:
            randomizer.close()
    return sorted(paths)
