"""Labelled grasp images for the CNN scorer, made in the simulator (`mrgpd gen-grasp-data`).

One scene (train split only) -> one rendered partial view -> the pipeline's own
clouds (scene cloud, per-object clouds from the simulator's instance masks) ->
`scene_candidates` -> grasp images, exactly as at inference. Each candidate is
labelled on the ground truth: the world's true meshes sampled densely into points
with outward normals, scaled about the camera by the view's global depth-noise
factor so they register with what the camera saw (GIGA's noise scales a whole depth
image by about 3 %, which no image can reveal); a grasp is positive when it is
antipodal on that surface
(GPD's test, mrgpd.candidates.antipodal) and its open hand collides with neither
the true surfaces nor the table (mrgpd.candidates.collision on the dense samples).
Classes are balanced per scene. A few candidates of each class are also executed
in PyBullet, each on a fresh copy of the scene (same seed, same settled poses), to
measure how well the geometric label predicts a physical success.

The shards it writes are described in docs/FORMATS.md ("Grasp-label data"); the scorer
reads them with mrgpd.scoring.dataset.load_shards.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..candidates import scene_candidates
from ..config import Config
from ..descriptors import grasp_images_for
from ..eval.ground_truth import TABLE_PLANE_WORLD, GraspJudge, sample_surfaces
from ..perception import object_clouds, scene_cloud
from ..sim import World
from ..sim.record import scene_seed
from ..types import InstanceMasks

@dataclass
class SceneSamples:
    """What one scene contributes. images (n,C,S,S) uint8, labels (n,) uint8 (on the true geometry
    registered to the view's depth scale), widths (n,), left/right (n,) antipodal contact counts,
    labels_true (n,) uint8 (on the true geometry as placed); physical: one dict per executed grasp
    {"geometric": 0/1, "geometric_true": 0/1, "success": bool, "reason": str}."""

    index: int
    images: np.ndarray
    labels: np.ndarray
    widths: np.ndarray
    left: np.ndarray
    right: np.ndarray
    labels_true: np.ndarray
    physical: list = field(default_factory=list)
    candidates: int = 0
    positives: int = 0
    objects: int = 0
    depth_scale: float = 1.0


def depth_scale_of_view(world, frame) -> float:
    """The global depth scale the noise model gave `frame` (GIGA's per-image multiplicative Gamma
    noise, about 3 % at the default shape): median of noisy / exact depth over valid pixels."""
    exact = world.render(frame.T_world_camera, noise=False).depth_m
    valid = (exact > 0) & (frame.depth_m > 0)
    return float(np.median(frame.depth_m[valid] / exact[valid])) if valid.any() else 1.0


def label_on_ground_truth(world, poses: np.ndarray, gripper, cfg: Config, rng: np.random.Generator,
                          spacing: float = 0.002, scale: float = 1.0, centre: np.ndarray | None = None):
    """(antipodal result, collision_free (N,)) of grasps `poses` (N,4,4, world) on the world's true
    geometry (eval.ground_truth.GraspJudge): the meshes sampled into dense points with outward
    normals, and the table plane.

    scale, centre: the true geometry is first scaled by `scale` about `centre` (the camera), which
    registers it to a view whose depth was scaled by that factor (see depth_scale_of_view).
    """
    meshes = {o.instance_id: world.object_mesh(o.instance_id) for o in world.objects()}
    truth = sample_surfaces(meshes, rng, spacing)
    objects = truth.instance_ids > 0
    points, plane = truth.points[objects], TABLE_PLANE_WORLD.copy()
    if scale != 1.0:
        c = np.zeros(3) if centre is None else np.asarray(centre, dtype=np.float64)
        points = c + scale * (points - c)
        plane[3] = -c[2] * (1.0 - scale)          # z = 0 maps to z = c_z (1 - scale)
    judge = GraspJudge(points, truth.normals[objects], gripper, cfg, plane)
    return judge.antipodal_test(poses), judge.collision_free(poses)


def make_scene(cfg: Config, seed: int, index: int):
    """A fresh World holding scene `index` of the run (pile on even indices, packed on odd)."""
    world = World(cfg, seed=scene_seed(seed, index))
    world.reset_scene("pile" if index % 2 == 0 else "packed", cfg.sim.objects, "train")
    return world


def scene_samples(cfg: Config, seed: int, index: int, per_class: int = 40, max_candidates: int = 600,
                  execute_per_class: int = 1, samples_per_object: int | None = None) -> SceneSamples:
    """Generate, image, label and balance the candidates of one scene; execute a few physically.

    The candidate search draws `samples_per_object` GPD samples for each object of the scene
    (gen-grasp-data --samples); None: cfg.candidates.num_samples for the whole scene, as the
    pipeline does."""
    d = cfg.descriptors
    empty = SceneSamples(index, np.zeros((0, d.channels, d.image_size, d.image_size), np.uint8),
                         np.zeros(0, np.uint8), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64),
                         np.zeros(0, np.uint8))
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
        per_scene = cfg.candidates if samples_per_object is None else dataclasses.replace(
            cfg.candidates, num_samples=samples_per_object * max(len(objects), 1))
        cands = scene_candidates(objects, scene.points, world.gripper, per_scene, cfg.perception,
                                 int(rng.integers(2 ** 31)), viewpoint, frame="world")
        n_cands = len(cands)
        if n_cands == 0:
            return empty
        if n_cands > max_candidates:
            cands = cands[np.sort(rng.choice(n_cands, max_candidates, replace=False))]
        # Two labels on the true geometry: as placed (what execution meets) and registered to this
        # view's global depth scale (what the image can show); training uses the registered one,
        # the noise's unobservable global shift being no property of the grasp.
        ap_true, free_true = label_on_ground_truth(world, cands.poses, world.gripper, cfg, rng)
        scale = depth_scale_of_view(world, frame)
        ap, free = label_on_ground_truth(world, cands.poses, world.gripper, cfg, rng, scale=scale,
                                         centre=viewpoint)
        label = ap.antipodal & free
        label_true = ap_true.antipodal & free_true
        pos, neg = np.flatnonzero(label), np.flatnonzero(~label)
        k = min(len(pos), len(neg), per_class)
        pick = np.concatenate([rng.choice(pos, k, replace=False), rng.choice(neg, k, replace=False)])
        chosen = cands[pick]
        d_u8 = dataclasses.replace(d, dtype="uint8")
        images = grasp_images_for(scene, chosen, world.gripper, d_u8, viewpoint)
        out = SceneSamples(index, images, label[pick].astype(np.uint8), chosen.widths, ap.left[pick],
                           ap.right[pick], label_true[pick].astype(np.uint8), candidates=n_cands,
                           positives=int(label.sum()), objects=len(world.objects()), depth_scale=scale)
    finally:
        world.close()
    # Physical check: the first `execute_per_class` picks of each class, each on a fresh copy.
    for j in list(range(min(execute_per_class, k))) + list(range(k, k + min(execute_per_class, k))):
        fresh = make_scene(cfg, seed, index)
        try:
            outcome = fresh.execute_grasp(chosen.poses[j], float(chosen.widths[j]))
        finally:
            fresh.close()
        out.physical.append({"geometric": int(out.labels[j]), "geometric_true": int(out.labels_true[j]),
                             "success": bool(outcome.success), "reason": outcome.reason})
    return out


def agreement(physical: list[dict], key: str = "geometric") -> dict:
    """How well a geometric label (`key` of each executed grasp) predicts the physical outcome."""
    geo = np.array([p[key] for p in physical], bool)
    ok = np.array([p["success"] for p in physical], bool)
    n = len(geo)
    if n == 0:
        return {"executed": 0}
    reasons = sorted({p["reason"] for p in physical})
    return {
        "executed": n,
        "agreement": float(np.mean(geo == ok)),
        "success_given_positive": float(ok[geo].mean()) if geo.any() else None,
        "success_given_negative": float(ok[~geo].mean()) if (~geo).any() else None,
        "executed_positive": int(geo.sum()),
        "executed_negative": int((~geo).sum()),
        "reasons_positive": {r: int(sum(1 for p, g in zip(physical, geo) if g and p["reason"] == r)) for r in reasons},
        "reasons_negative": {r: int(sum(1 for p, g in zip(physical, geo) if not g and p["reason"] == r))
                             for r in reasons},
    }
