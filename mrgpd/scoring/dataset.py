"""Labelled grasp images for the CNN scorer, made in the simulator.

One scene (train split only) -> one rendered partial view -> the pipeline's own
clouds (scene cloud, per-object clouds from the simulator's instance masks) ->
`generate_candidates` -> grasp images, exactly as at inference. Each candidate is
labelled on the ground truth: the world's true meshes sampled densely into points
with outward normals; a grasp is positive when it is antipodal on that surface
(GPD's test, mrgpd.candidates.antipodal) and its open hand collides with neither
the true surfaces nor the table (mrgpd.candidates.collision on the dense samples).
Classes are balanced per scene. A few candidates of each class are also executed
in PyBullet, each on a fresh copy of the scene (same seed, same settled poses), to
measure how well the geometric label predicts a physical success.

Shards: `shard_XXXXX.npz` with images (n,C,S,S) uint8, labels (n,) uint8,
scene (n,) int32, widths (n,) float16, antipodal_left/right (n,) uint8.
`summary.json` holds the counts, the physical agreement and the config.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import Config
from ..errors import InputError

TABLE_PLANE = np.array([0.0, 0.0, 1.0, 0.0])   # the simulator's table top is z = 0 (world frame)


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene `index` of a run seeded `seed` (independent streams per scene)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


@dataclass
class SceneSamples:
    """What one scene contributes. images (n,C,S,S) uint8, labels (n,) uint8, widths (n,),
    left/right (n,) antipodal contact counts on the true surface; physical: one dict per
    executed grasp {"geometric": 0/1, "success": bool, "reason": str}."""

    index: int
    images: np.ndarray
    labels: np.ndarray
    widths: np.ndarray
    left: np.ndarray
    right: np.ndarray
    physical: list = field(default_factory=list)
    candidates: int = 0
    positives: int = 0
    objects: int = 0


def label_on_ground_truth(world, poses: np.ndarray, gripper, cfg: Config, rng: np.random.Generator,
                          spacing: float = 0.002):
    """(antipodal result, collision_free (N,)) of grasps `poses` (N,4,4, world) on the world's true geometry."""
    from ..candidates.antipodal import antipodal_test
    from ..candidates.collision import SceneCollider
    from ..eval.ground_truth import sample_surfaces

    meshes = {o.instance_id: world.object_mesh(o.instance_id) for o in world.objects()}
    gt = sample_surfaces(meshes, rng, spacing)
    c = cfg.candidates
    ap = antipodal_test(poses, gt.points, gt.normals, gripper, c.friction_deg, c.antipodal_min_contacts,
                        c.contact_thresh)
    free = SceneCollider(gt.points, TABLE_PLANE, c.point_radius, 0.001).collision_free(poses, gripper)
    return ap, free


def make_scene(cfg: Config, seed: int, index: int):
    """A fresh World holding scene `index` of the run (pile on even indices, packed on odd)."""
    from ..sim import World

    world = World(cfg, seed=scene_seed(seed, index))
    world.reset_scene("pile" if index % 2 == 0 else "packed", cfg.sim.objects, "train")
    return world


def scene_samples(cfg: Config, seed: int, index: int, per_class: int = 40, max_candidates: int = 600,
                  execute_per_class: int = 1) -> SceneSamples:
    """Generate, image, label and balance the candidates of one scene; execute a few physically."""
    from ..candidates import generate_candidates
    from ..descriptors import grasp_images_for
    from ..perception import object_clouds, scene_cloud
    from ..types import GraspSet, InstanceMasks

    d = cfg.descriptors
    empty = SceneSamples(index, np.zeros((0, d.channels, d.image_size, d.image_size), np.uint8),
                         np.zeros(0, np.uint8), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64))
    rng = np.random.default_rng(scene_seed(seed, index) + 1)
    world = make_scene(cfg, seed, index)
    try:
        if not world.objects():
            return empty
        frame = world.render()
        viewpoint = frame.T_world_camera[:3, 3]
        scene = scene_cloud(frame, cfg.perception)
        masks = InstanceMasks.from_id_image(frame.instances)
        objects = object_clouds(frame, masks, cfg.perception, scene)
        cands = GraspSet.concatenate([generate_candidates(o, scene.points, world.gripper, cfg.candidates, rng,
                                                          viewpoint=viewpoint) for o in objects], frame="world")
        n_cands = len(cands)
        if n_cands == 0:
            return empty
        if n_cands > max_candidates:
            cands = cands[np.sort(rng.choice(n_cands, max_candidates, replace=False))]
        ap, free = label_on_ground_truth(world, cands.poses, world.gripper, cfg, rng)
        label = ap.antipodal & free
        pos, neg = np.flatnonzero(label), np.flatnonzero(~label)
        k = min(len(pos), len(neg), per_class)
        pick = np.concatenate([rng.choice(pos, k, replace=False), rng.choice(neg, k, replace=False)])
        chosen = cands[pick]
        d_u8 = dataclasses.replace(d, dtype="uint8")
        images = grasp_images_for(scene, chosen, world.gripper, d_u8, viewpoint)
        out = SceneSamples(index, images, label[pick].astype(np.uint8), chosen.widths, ap.left[pick],
                           ap.right[pick], candidates=n_cands, positives=int(label.sum()),
                           objects=len(world.objects()))
    finally:
        world.close()
    # Physical check: the first `execute_per_class` picks of each class, each on a fresh copy.
    for j in list(range(min(execute_per_class, k))) + list(range(k, k + min(execute_per_class, k))):
        fresh = make_scene(cfg, seed, index)
        try:
            outcome = fresh.execute_grasp(chosen.poses[j], float(chosen.widths[j]))
        finally:
            fresh.close()
        out.physical.append({"geometric": int(out.labels[j]), "success": bool(outcome.success),
                             "reason": outcome.reason})
    return out


def agreement(physical: list[dict]) -> dict:
    """How well the geometric label predicts the physical outcome, over executed grasps."""
    geo = np.array([p["geometric"] for p in physical], bool)
    ok = np.array([p["success"] for p in physical], bool)
    n = len(geo)
    if n == 0:
        return {"executed": 0}
    return {
        "executed": n,
        "agreement": float(np.mean(geo == ok)),
        "success_given_positive": float(ok[geo].mean()) if geo.any() else None,
        "success_given_negative": float(ok[~geo].mean()) if (~geo).any() else None,
        "executed_positive": int(geo.sum()),
        "executed_negative": int((~geo).sum()),
        "reasons_negative": {r: int(sum(1 for p in physical if not p["geometric"] and p["reason"] == r))
                             for r in sorted({p["reason"] for p in physical})},
        "reasons_positive": {r: int(sum(1 for p in physical if p["geometric"] and p["reason"] == r))
                             for r in sorted({p["reason"] for p in physical})},
    }


class ShardWriter:
    """Collects `SceneSamples` and writes a shard every `shard_size` samples."""

    def __init__(self, out_dir: str | Path, shard_size: int = 4000) -> None:
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.shard_size = shard_size
        self._buf: list[SceneSamples] = []
        self._n = 0
        self.shards = len(sorted(self.dir.glob("shard_*.npz")))

    def add(self, s: SceneSamples) -> None:
        if len(s.labels):
            self._buf.append(s)
            self._n += len(s.labels)
        if self._n >= self.shard_size:
            self.flush()

    def flush(self) -> None:
        if not self._buf:
            return
        b = self._buf
        path = self.dir / f"shard_{self.shards:05d}.npz"
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(
            tmp, images=np.concatenate([s.images for s in b]), labels=np.concatenate([s.labels for s in b]),
            scene=np.concatenate([np.full(len(s.labels), s.index, np.int32) for s in b]),
            widths=np.concatenate([s.widths for s in b]).astype(np.float16),
            antipodal_left=np.concatenate([np.minimum(s.left, 255) for s in b]).astype(np.uint8),
            antipodal_right=np.concatenate([np.minimum(s.right, 255) for s in b]).astype(np.uint8))
        tmp.replace(path)
        self.shards += 1
        self._buf, self._n = [], 0


def write_summary(out_dir: str | Path, summary: dict) -> Path:
    path = Path(out_dir) / "summary.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(summary, indent=2))
    tmp.replace(path)
    return path


def load_shards(data_dir: str | Path) -> dict[str, np.ndarray]:
    """All shards of a data folder concatenated: images (N,C,S,S) uint8, labels (N,), scene (N,)."""
    d = Path(data_dir)
    if not d.is_dir():
        raise InputError(f"{d}: data folder not found (make it with `mrgpd gen-grasp-data`)")
    files = sorted(d.glob("shard_*.npz"))
    files = [f for f in files if not f.name.endswith(".tmp.npz")]
    if not files:
        raise InputError(f"{d}: no shard_*.npz files (make them with `mrgpd gen-grasp-data`)")
    parts: dict[str, list] = {"images": [], "labels": [], "scene": []}
    for f in files:
        try:
            with np.load(f) as z:
                for k in parts:
                    parts[k].append(z[k])
        except (OSError, KeyError, ValueError) as e:
            raise InputError(f"{f}: not a grasp-data shard ({e})") from None
    return {k: np.concatenate(v) for k, v in parts.items()}
