"""The MR-GPD pipeline: segmenter -> object clouds -> candidates -> grasp images -> scores -> screening.

`GraspPipeline` composes the stages the way torchvision's GeneralizedRCNN
composes its parts: each is passed in (or built from the config), has a small
protocol, and can be swapped (oracle / geometric segmenter, antipodal scorer,
screening off). `GraspPlanner` is the small public API a motion planner uses.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .config import Config, load_config
from .errors import InputError
from .geometry import invert
from .gripper import GripperGeometry
from .perception import object_clouds, points_to_cloud, scene_cloud
from .segmentation.geometric import add_unexplained_clusters
from .types import GraspSet, InstanceMasks, ObjectCloud, RGBDFrame

STAGES = ("segmentation", "cloud", "candidates", "descriptors", "scoring", "screening")


@dataclass
class PipelineResult:
    """What one run of the pipeline found, all in the world frame.

    grasps: the best grasp per target, best first.  grasps_depth_tolerant: (T,) bool, which of
    them passed the depth-tolerance check (mrgpd.candidates.depth_tolerance; chosen first).
    candidates: every scored candidate with its target id (after screening when on).
    objects: the object clouds the grasps are for.  masks: the segmentation (None for
    point-cloud input): the segmenter's masks, then the last `num_unexplained` ones, clusters
    that no mask explained (segmentation.geometric.add_unexplained_clusters; made in the
    "cloud" stage).  timing_s: seconds per stage + total.
    """

    grasps: GraspSet
    candidates: GraspSet
    objects: list[ObjectCloud]
    masks: InstanceMasks | None
    scene: ObjectCloud
    timing_s: dict = field(default_factory=dict)
    grasps_depth_tolerant: np.ndarray | None = None
    num_unexplained: int = 0

    def segmenter_masks(self) -> InstanceMasks | None:
        """The segmenter's own masks, without the unexplained clusters added after it."""
        if self.masks is None or self.num_unexplained == 0:
            return self.masks
        k = len(self.masks) - self.num_unexplained
        return InstanceMasks(self.masks.masks[:k], self.masks.instance_ids[:k], self.masks.labels[:k],
                             self.masks.scores[:k])

    def labels(self) -> dict[int, str]:
        return {o.instance_id: o.label for o in self.objects}


def _targets_filter(objects: list[ObjectCloud], target) -> list[ObjectCloud]:
    if target is None:
        return objects
    wanted = [target] if isinstance(target, str) else list(target)
    return [o for o in objects if o.label in wanted]


class GraspPipeline:
    """Composes the stages; `run(frame)` for RGB-D input, `run_cloud(points)` for a point cloud."""

    def __init__(self, cfg: Config, segmenter=None, scorer=None, gripper: GripperGeometry | None = None) -> None:
        from .candidates import scene_candidates, seeded_scene_geometry, tolerant_among_best
        from .descriptors.grasp_images import grasp_images_for

        import torch

        self.cfg = cfg
        torch.set_num_threads(max(1, cfg.runtime.threads))  # runtime.threads, for every user of the pipeline
        self.gripper = gripper or GripperGeometry.load(cfg.sim.gripper)
        if scorer is None:
            from .scoring import load_scorer
            scorer = load_scorer(cfg)
        self._segmenter = segmenter  # built on first RGB-D input: point clouds do not need it
        self.scorer = scorer
        self._candidates = scene_candidates
        self._scene_geometry = seeded_scene_geometry
        self._tolerant = tolerant_among_best
        self._images = grasp_images_for

    @property
    def segmenter(self):
        if self._segmenter is None:
            from .segmentation import load_segmenter
            self._segmenter = load_segmenter(self.cfg)
        return self._segmenter

    # ---- stages ---------------------------------------------------------------------
    def known_classes(self) -> list[str] | None:
        """Classes a target may name: the segmenter's (Mask R-CNN's from its weights file; the
        geometric segmenter's only label is 'object'); None where the segmenter does not say
        (the oracle), and then an absent class simply yields no grasps."""
        if self.cfg.segmentation.kind == "geometric":
            return ["object"]
        # A Mask R-CNN's generic class ("object") is no target: `target_classes` leaves it out.
        names = getattr(self.segmenter, "target_classes", None)
        if names is None:
            names = getattr(self.segmenter, "class_names", None)
        return None if names is None else list(names)

    def _check_target(self, target) -> None:
        known = None if target is None else self.known_classes()
        if known is None:
            return
        for t in [target] if isinstance(target, str) else target:
            if t not in known:
                raise InputError(f"target: unknown class '{t}' (known: {', '.join(known)})")

    def _grasp_objects(self, scene: ObjectCloud, objects: list[ObjectCloud], masks: InstanceMasks | None,
                       timing: dict, seed: int, camera_world: np.ndarray,
                       approach_viewpoint: np.ndarray | None) -> tuple[GraspSet, np.ndarray, GraspSet]:
        """Candidates on each object, screening (or nearest-object assignment), images and scores
        of the survivors, then the best per target, depth-tolerant ones first. `camera_world` (3,)
        is where the view was taken from (occlusion channels); `approach_viewpoint` limits approach
        directions to a cone around the line of sight and is where range errors run along (None:
        any approach, no depth-tolerance check). Returns (best, its depth-tolerant flags, candidates)."""
        from .screening import assign_nearest_object, label_points, screen_candidates, select_best_per_target

        cfg = self.cfg
        t = time.perf_counter()
        geometry = self._scene_geometry(scene.points, cfg.candidates, seed, approach_viewpoint)
        cands = self._candidates(objects, scene.points, self.gripper, cfg.candidates, seed, approach_viewpoint,
                                 threads=cfg.runtime.threads, frame=scene.frame, scene=geometry)
        timing["candidates"] = time.perf_counter() - t

        # Screening first: it needs no scores, and the candidates it drops need no images.
        t = time.perf_counter()
        if cfg.screening.enabled and masks is not None:
            ids = label_points(scene.pixel_index, masks)
            res = screen_candidates(cands, scene.points, ids, self.gripper, cfg.screening,
                                    cfg.candidates.approach_distance, threads=cfg.runtime.threads)
            cands = cands[res.keep]
        else:
            # The ablation (and point clouds without masks): nearest-object assignment.
            cands = assign_nearest_object(cands, objects)
        timing["screening"] = time.perf_counter() - t

        t = time.perf_counter()
        images = None
        if getattr(self.scorer, "needs_images", True):
            images = self._images(scene, cands, self.gripper, cfg.descriptors, camera_world,
                                  threads=cfg.runtime.threads)
        timing["descriptors"] = time.perf_counter() - t

        t = time.perf_counter()
        scores = self.scorer.score(images, cands, scene) if len(cands) else np.zeros(0)
        cands = cands.with_scores(scores)
        timing["scoring"] = time.perf_counter() - t

        t = time.perf_counter()
        tolerant = self._tolerant(cands, objects, geometry.collider, approach_viewpoint, self.gripper, cfg.candidates,
                                  threads=cfg.runtime.threads)
        best, best_tolerant = select_best_per_target(cands, prefer=tolerant)  # the best survivor per target
        timing["screening"] += time.perf_counter() - t
        return best, best_tolerant, cands.sorted_by_score()

    def run(self, frame: RGBDFrame, target=None, seed: int | None = None) -> PipelineResult:
        """Grasps for an RGB-D frame (world frame). `target`: a class name or an ordered list of them."""
        self._check_target(target)
        timing: dict = {}
        t0 = time.perf_counter()
        if self.cfg.runtime.threads > 1:
            # The scene cloud needs no masks: it is made (numpy and Open3D, mostly one core) while
            # the Mask R-CNN runs; "cloud" is then what is left of it after the masks, plus the crops.
            with ThreadPoolExecutor(max_workers=1) as pool:
                scene_future = pool.submit(scene_cloud, frame, self.cfg.perception)
                masks = self.segmenter.segment(frame)
                timing["segmentation"] = time.perf_counter() - t0
                t = time.perf_counter()
                scene = scene_future.result()
        else:
            masks = self.segmenter.segment(frame)
            timing["segmentation"] = time.perf_counter() - t0
            t = time.perf_counter()
            scene = scene_cloud(frame, self.cfg.perception)
        seed = self.cfg.candidates.seed if seed is None else seed
        num_found = len(masks)
        if self.cfg.segmentation.unexplained_clusters and self.cfg.segmentation.kind != "geometric":
            masks = add_unexplained_clusters(masks, scene, self.cfg.segmentation, frame.shape, seed)
        objects = _targets_filter(object_clouds(frame, masks, self.cfg.perception, scene), target)
        timing["cloud"] = time.perf_counter() - t
        camera_world = np.asarray(frame.T_world_camera)[:3, 3]
        best, tolerant, cands = self._grasp_objects(scene, objects, masks, timing, seed, camera_world, camera_world)
        if target is not None and not isinstance(target, str):
            order = _order_by_targets(best, tolerant, objects, list(target))
            best, tolerant = best[order], tolerant[order]
        timing["total"] = time.perf_counter() - t0
        return PipelineResult(best, cands, objects, masks, scene, timing, tolerant, len(masks) - num_found)

    def run_cloud(self, points: np.ndarray, T_world_camera: np.ndarray | None = None, target=None,
                  seed: int | None = None) -> PipelineResult:
        """Grasps for a point cloud in the camera frame (camera at the origin), without Mask R-CNN:
        objects come from the geometric segmenter (table plane + Euclidean clusters)."""
        from .segmentation.geometric import cluster_cloud

        if target is not None:
            raise InputError("target: a point cloud has no classes; --target needs an RGB-D scene")
        timing: dict = {"segmentation": 0.0}
        t0 = time.perf_counter()
        T_world_camera = np.eye(4) if T_world_camera is None else np.asarray(T_world_camera, dtype=np.float64)
        # Voxels, normals (towards the camera at the origin) and clusters in the camera frame,
        # where the table is found without knowing which way is up; then into the world.
        points = np.asarray(points, dtype=np.float64)
        finite = points[np.all(np.isfinite(points), axis=1)]
        viewpoint = np.zeros(3)
        if len(finite) and np.all(finite.min(axis=0) < 0) and np.all(finite.max(axis=0) > 0):
            # The camera sits inside the cloud's box: a complete (merged) scan of an object, not one
            # view. Orient normals away from the centroid and let the hand approach from any side.
            viewpoint = None
        scene_camera = points_to_cloud(points, np.zeros(3), self.cfg.perception, "camera",
                                       outward_from_centroid=viewpoint is None)
        t = time.perf_counter()
        labels = cluster_cloud(scene_camera.points, self.cfg.segmentation)
        timing["segmentation"] = time.perf_counter() - t
        R, p = T_world_camera[:3, :3], T_world_camera[:3, 3]
        scene = ObjectCloud(0, "scene", scene_camera.points @ R.T + p, scene_camera.normals @ R.T,
                            scene_camera.pixel_index, 1.0, "world")
        objects = []
        for k in np.unique(labels[labels >= 0]):
            sel = labels == k
            if sel.sum() >= self.cfg.perception.min_object_points:
                objects.append(ObjectCloud(int(k) + 1, "object", scene.points[sel], scene.normals[sel],
                                           scene.pixel_index[sel], 1.0, "world"))
        timing["cloud"] = time.perf_counter() - t0 - timing["segmentation"]
        seed = self.cfg.candidates.seed if seed is None else seed
        camera_world = T_world_camera[:3, 3]
        best, tolerant, cands = self._grasp_objects(scene, objects, None, timing, seed, camera_world,
                                                    None if viewpoint is None else camera_world)
        timing["total"] = time.perf_counter() - t0
        return PipelineResult(best, cands, objects, None, scene, timing, tolerant)


def _order_by_targets(best: GraspSet, tolerant: np.ndarray, objects: list[ObjectCloud], order: list[str]) -> np.ndarray:
    """The order (T,) of per-target grasps by the position of their class in `order`, then
    depth-tolerant first, then by score."""
    label = {o.instance_id: o.label for o in objects}
    rank = np.array([order.index(label[int(i)]) for i in best.instance_ids], dtype=np.int64)
    return np.lexsort((-best.scores, ~np.asarray(tolerant, bool), rank))


class GraspPlanner:
    """The Python API for motion planners.

        planner = GraspPlanner("configs/default.yaml")     # or a Config, or None for defaults
        grasps = planner.plan(frame, target="mug")          # GraspSet, world frame, best first
    """

    def __init__(self, config: Config | str | None = None, **pipeline_kwargs) -> None:
        cfg = config if isinstance(config, Config) else load_config(config)
        self.pipeline = GraspPipeline(cfg, **pipeline_kwargs)

    def plan(self, frame: RGBDFrame, target=None, frame_out: str = "world") -> GraspSet:
        """Best grasp per target object; `frame_out` 'world' or 'camera'."""
        grasps = self.pipeline.run(frame, target).grasps
        if frame_out == "camera":
            return grasps.transformed(invert(frame.T_world_camera), "camera")
        if frame_out != "world":
            raise InputError(f"frame: expected 'world' or 'camera', got {frame_out!r}")
        return grasps
