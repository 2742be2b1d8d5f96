"""The MR-GPD pipeline: segmenter -> object clouds -> candidates -> grasp images -> scores -> screening.

`GraspPipeline` composes the stages the way torchvision's GeneralizedRCNN
composes its parts: each is passed in (or built from the config), has a small
protocol, and can be swapped (oracle / geometric segmenter, antipodal scorer,
screening off). `GraspPlanner` is the small public API a motion planner uses.
"""
from __future__ import annotations

import functools
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from .candidates import CandidateSampler
from .candidates.depth_tolerance import guarded_overshoot
from .candidates.generate import support_rng
from .config import Config, load_config, parse_workspace
from .depth_scale import NOT_KNOWN, DepthScale, calibrate_frame
from .descriptors import GraspImageDescriber
from .errors import InputError
from .geometry import invert, rigid_transform
from .gripper import GripperGeometry
from .io import check_cloud_scale, finite_points
from .perception import crop_workspace, object_clouds, points_to_cloud, scene_cloud
from .scoring import load_scorer
from .screening import GraspSelector
from .segmentation import load_segmenter
from .segmentation.geometric import add_unexplained_clusters, cluster_cloud
from .support_plane import SupportPlane, find_support_plane, frame_in_world
from .types import GraspSet, InstanceMasks, ObjectCloud, RGBDFrame


class StageTimer:
    """Seconds per named stage: wall clock (`wall`, perf_counter) and this process's CPU time over
    all its threads (`cpu`, process_time: what a stage costs when other jobs share the cores).
    `with timer("name"):` times a block; a stage timed twice adds up; `finish()` sets "total"."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._t0, self._c0 = time.perf_counter(), time.process_time()

    @contextmanager
    def __call__(self, name: str):
        t, c = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - t, time.process_time() - c)

    def add(self, name: str, wall: float, cpu: float = 0.0) -> None:
        self.wall[name] = self.wall.get(name, 0.0) + wall
        self.cpu[name] = self.cpu.get(name, 0.0) + cpu

    def finish(self) -> None:
        self.wall["total"] = time.perf_counter() - self._t0
        self.cpu["total"] = time.process_time() - self._c0


@dataclass
class PipelineResult:
    """What one run of the pipeline found, all in the world frame.

    grasps: the best grasp per target, best first.  grasps_depth_tolerant: (T,) bool, which of
    them passed the depth-tolerance check (mrgpd.candidates.depth_tolerance; chosen first).
    candidates: every scored candidate with its target id (after screening when on).
    objects: the object clouds the grasps are for.  masks: the segmentation (None for
    point-cloud input): the segmenter's masks, completed by the clusters of points no mask
    explained (segmentation.geometric.add_unexplained_clusters, in the "cloud" stage: each joins
    the mask it continues, or is one of the last `num_unexplained` masks); `network_masks`: the
    segmenter's own, as it gave them.  timing_s: wall seconds per stage + total; cpu_s: the
    same in process CPU seconds.  table_plane: (4,) the plane every hand was kept above (world frame: the support
    plane, or where that was refused the floor through the lowest points), or None.  support: the
    scene's support plane (mrgpd.support_plane, world frame), the one every stage used; None with
    table removal off.  num_samples: the samples drawn over all objects.  depth_scale: the view's
    range scale, measured against a known table and divided out of the depth before planning
    (mrgpd.depth_scale; NOT_KNOWN where no table height was known).  grasps_guarded_overshoot:
    (T,) m per grasp, how far past it an approach that halts at its first contact may aim
    (candidates.depth_tolerance.guarded_overshoot); a plain move goes to the pose.
    """

    grasps: GraspSet
    candidates: GraspSet
    objects: list[ObjectCloud]
    masks: InstanceMasks | None
    scene: ObjectCloud
    timing_s: dict = field(default_factory=dict)
    grasps_depth_tolerant: np.ndarray | None = None
    num_unexplained: int = 0
    cpu_s: dict = field(default_factory=dict)
    table_plane: np.ndarray | None = None
    num_samples: int = 0
    support: SupportPlane | None = None
    depth_scale: DepthScale = NOT_KNOWN
    network_masks: InstanceMasks | None = None
    grasps_guarded_overshoot: np.ndarray | None = None

    def segmenter_masks(self) -> InstanceMasks | None:
        """The segmenter's own masks, without the unexplained clusters joined or added after it."""
        return self.masks if self.network_masks is None else self.network_masks

    def labels(self) -> dict[int, str]:
        return {o.instance_id: o.label for o in self.objects}


def _targets_filter(objects: list[ObjectCloud], target) -> list[ObjectCloud]:
    if target is None:
        return objects
    wanted = [target] if isinstance(target, str) else list(target)
    return [o for o in objects if o.label in wanted]


IMAGE_BATCHES_AT_ONCE = 4   # scorer batches imaged and scored together (the pipeline's memory bound)


def _in_torch_threads(method):
    """`method` run with torch's threads at self.cfg.runtime.threads, put back after."""
    @functools.wraps(method)
    def run_in_threads(self, *args, **kwargs):
        if sys.modules.get("torch") is None:  # no torch stage was built (each loads torch when it is): none to thread
            return method(self, *args, **kwargs)
        from .torch_utils import torch_threads  # lazy: it imports torch, which a network stage has loaded by now

        with torch_threads(self.cfg.runtime.threads):
            return method(self, *args, **kwargs)
    return run_in_threads


class GraspPipeline:
    """Composes the stages; `run(frame)` for RGB-D input, `run_cloud(points)` for a point cloud."""

    def __init__(self, cfg: Config, segmenter=None, sampler=None, describer=None, scorer=None, selector=None,
                 gripper: GripperGeometry | None = None) -> None:
        """Each stage is the one passed, else built from `cfg` (the segmenter on first RGB-D input:
        point clouds do not need it). Stages work with `cfg.runtime.threads` threads; torch's
        thread count is set to it for the length of each run only."""
        self.cfg = cfg
        parse_workspace(cfg.perception.workspace, "perception.workspace")  # a bad box fails before any work
        self.gripper = gripper or GripperGeometry.load(cfg.gripper)
        threads = cfg.runtime.threads
        self._segmenter = segmenter
        self.sampler = sampler or CandidateSampler(cfg.candidates, cfg.perception, self.gripper, threads)
        self.describer = describer or GraspImageDescriber(cfg.descriptors, self.gripper, threads)
        if scorer is None:
            scorer = load_scorer(cfg)
        self.scorer = scorer
        self.selector = selector or GraspSelector(cfg.screening, cfg.candidates, self.gripper, threads)

    @property
    def segmenter(self):
        if self._segmenter is None:
            self._segmenter = load_segmenter(self.cfg)
        return self._segmenter

    @_in_torch_threads
    def segment(self, frame: RGBDFrame) -> InstanceMasks:
        """The segmenter's masks of `frame` alone (no grasps), with the runs' torch threads."""
        return self.segmenter.segment(frame)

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
                       timer: StageTimer, seed: int, camera_world: np.ndarray,
                       approach_viewpoint: np.ndarray | None, support: SupportPlane | None = None,
                       up: np.ndarray | None = None, workspace=None,
                       calibrated: bool = False) -> tuple[GraspSet, np.ndarray, GraspSet, dict]:
        """Candidates on each object, screening (or nearest-object assignment), images and scores
        of the survivors, then the best per target, depth-tolerant ones first; each stage timed by
        `timer`. `camera_world` (3,) is where the view was taken from (occlusion channels);
        `approach_viewpoint` limits approach directions to a cone around the line of sight and is
        where range errors run along (None: any approach, no depth-tolerance check). `support`: the
        scene's support plane (None: found here, with `up`). Grasps centred outside the `workspace`
        box (world frame) are dropped. `calibrated`: the view's depth scale was measured against a
        stated table, so the best are checked against candidates.depth_tolerance_calibrated alone
        and get no guarded overshoot; else against candidates.depth_tolerance_wide, then
        depth_tolerance (with candidates.depth_tolerance_far_contacts' half-grasp test where it
        is on), whose range error their overshoot covers. Returns (best, its
        depth-tolerant flags, candidates, {"table_plane", "num_samples", "support",
        "grasps_guarded_overshoot"})."""
        counts: dict = {}
        with timer("candidates"):
            geometry = self.sampler.scene_geometry(scene.points, seed, approach_viewpoint, support=support, up=up)
            cands = self.sampler.sample(objects, geometry, scene.points, seed, approach_viewpoint, scene.frame,
                                        counts)
            if workspace is not None and scene.frame == "world":
                box = np.asarray(workspace, dtype=np.float64)
                cands = cands[crop_workspace(cands.poses[:, :3, 3], box[:3], box[3:])]

        # Screening first: it needs no scores, and the candidates it drops need no images.
        with timer("screening"):
            cands = self.selector.screen(cands, scene, masks, objects)

        # Images are made and scored a few scorer batches at a time: a grasp's score depends on
        # its image alone, and all the images at once (54 kB a grasp) raised a frame's peak
        # memory by 80-190 MB.
        scores = np.zeros(len(cands))
        needs_images = getattr(self.scorer, "needs_images", True)
        step = IMAGE_BATCHES_AT_ONCE * max(1, int(getattr(self.scorer, "batch_size", 128)))
        timer.add("descriptors", 0.0)
        timer.add("scoring", 0.0)
        for s in range(0, len(cands), step):
            part = cands[s:s + step]
            with timer("descriptors"):
                images = self.describer.describe(scene, part, camera_world) if needs_images else None
            with timer("scoring"):
                scores[s:s + step] = self.scorer.score(images, part, scene)
            del images
        cands = cands.with_scores(scores)

        c = self.cfg.candidates
        fraction = c.depth_tolerance_calibrated if calibrated else c.depth_tolerance
        with timer("screening"):   # the wide check only where no table calibrated the view
            best, best_tolerant = self.selector.select(cands, objects, geometry.collider, approach_viewpoint,
                                                       fraction, 0.0 if calibrated else c.depth_tolerance_wide,
                                                       far_contacts=c.depth_tolerance_far_contacts and not calibrated)
        # No guarded overshoot after a calibration against the stated table: the depth then needs
        # no reach past the pose, and aiming 2 x 1 % past it emptied GIGA's closes on thin upright
        # objects (packed with the table, seed 3, 13 rounds: 55/62 with it, 62/62 without).
        overshoot = guarded_overshoot(best.poses, approach_viewpoint, 0.0 if calibrated else fraction)
        found = {"table_plane": geometry.table_plane, "num_samples": counts.get("samples", 0),
                 "support": geometry.support, "grasps_guarded_overshoot": overshoot}
        return best, best_tolerant, cands.sorted_by_score(), found

    @_in_torch_threads
    def run(self, frame: RGBDFrame, target=None, seed: int | None = None, masks: InstanceMasks | None = None,
            exclude: np.ndarray | None = None, workspace=None, table_prior: bool = True) -> PipelineResult:
        """Grasps for an RGB-D frame (world frame). `target`: a class name or an ordered list of them.
        `masks`: instance masks another segmenter made for this frame (SAM, a labelling tool, ...),
        used instead of ours; screening and targets as for ours (a target names their labels).
        `exclude`: (H,W) bool, pixels that are never targets (they stay obstacles). `workspace`: the
        target box [xmin, ymin, zmin, xmax, ymax, zmax] (world, m) for this frame (None: cfg's).
        `table_prior` False withholds a known table height for this frame (as perception.table_prior)."""
        if masks is None:
            self._check_target(target)
        elif masks.masks.shape[1:] != frame.shape:
            raise InputError(f"masks: {masks.masks.shape[2]}x{masks.masks.shape[1]} but the frame is "
                             f"{frame.shape[1]}x{frame.shape[0]}")
        workspace = self.cfg.perception.workspace if workspace is None else workspace
        frame = frame_in_world(frame)  # a frame read without extrinsics gets its world frame here
        segment = self.segmenter.segment if masks is None else (lambda _frame: masks)
        timer = StageTimer()
        with timer("cloud"):  # before anything reads the depth: every stage sees the calibrated one
            frame, depth_scale = calibrate_frame(frame, self.cfg.perception, table_prior)
        if self.cfg.runtime.threads > 1:
            # The scene cloud needs no masks: it is made (numpy and scipy, mostly one core) while
            # the Mask R-CNN runs; "cloud" is then what is left of it after the masks, plus the crops.
            with ThreadPoolExecutor(max_workers=1) as pool:
                with timer("segmentation"):
                    scene_future = pool.submit(scene_cloud, frame, self.cfg.perception)
                    masks = segment(frame)
                with timer("cloud"):
                    scene = scene_future.result()
        else:
            with timer("segmentation"):
                masks = segment(frame)
            with timer("cloud"):
                scene = scene_cloud(frame, self.cfg.perception)
        seed = self.cfg.candidates.seed if seed is None else seed
        num_found, network_masks = len(masks), masks
        camera_world = np.asarray(frame.T_world_camera)[:3, 3]
        with timer("cloud"):
            # One support plane per frame: the one its world frame was made from, where it was.
            support = frame.world_support if self.cfg.candidates.table_remove else None
            if support is None:
                support = scene_support(scene.points, self.cfg, seed, camera_world,
                                        depth_scale.table_height if depth_scale.applied else None)
            if self.cfg.segmentation.unexplained_clusters and self.cfg.segmentation.kind != "geometric":
                masks = add_unexplained_clusters(masks, scene, self.cfg.segmentation,
                                                 self.cfg.perception.table_distance, frame.shape, seed, support,
                                                 self.gripper.max_width)
            objects = _targets_filter(object_clouds(frame, masks, self.cfg.perception, scene), target)
            objects = restrict_targets(objects, workspace, exclude, frame.shape, self.cfg.perception.min_object_points)
        best, tolerant, cands, found = self._grasp_objects(
            scene, objects, masks, timer, seed, camera_world, camera_world, support, UP_WORLD, workspace,
            calibrated=depth_scale.applied)
        if target is not None and not isinstance(target, str):
            order = _order_by_targets(best, tolerant, objects, list(target))
            best, tolerant = best[order], tolerant[order]
            found["grasps_guarded_overshoot"] = found["grasps_guarded_overshoot"][order]
        timer.finish()
        return PipelineResult(best, cands, objects, masks, scene, timer.wall, tolerant, len(masks) - num_found,
                              timer.cpu, depth_scale=depth_scale, network_masks=network_masks, **found)

    @_in_torch_threads
    def run_cloud(self, points: np.ndarray, T_world_camera: np.ndarray | None = None, target=None,
                  seed: int | None = None, workspace=None) -> PipelineResult:
        """Grasps for a point cloud in the camera frame (camera at the origin), without Mask R-CNN:
        objects come from the geometric segmenter (table plane + Euclidean clusters)."""
        if target is not None:
            raise InputError("target: a point cloud has no classes; --target needs an RGB-D scene")
        timer = StageTimer()
        # The checks the service and the CLI make too: a rigid pose, finite points in metres.
        T_world_camera = np.eye(4) if T_world_camera is None else rigid_transform(T_world_camera, "T_world_camera")
        # Voxels, normals (towards the camera at the origin) and clusters in the camera frame,
        # where the table is found without knowing which way is up; then into the world.
        with timer("cloud"):
            points = finite_points(points, "points")
            check_cloud_scale(points, "points")
            viewpoint = np.zeros(3)
            if len(points) and np.all(points.min(axis=0) < 0) and np.all(points.max(axis=0) > 0):
                # The camera sits inside the cloud's box: a complete (merged) scan of an object, not
                # one view. Orient normals away from the centroid and let the hand approach from any side.
                viewpoint = None
            scene_camera = points_to_cloud(points, np.zeros(3), self.cfg.perception, "camera",
                                           outward_from_centroid=viewpoint is None)
        with timer("segmentation"):
            labels = cluster_cloud(scene_camera.points, self.cfg.segmentation, self.cfg.perception.table_distance,
                                   wall_extent=self.gripper.max_width)
        with timer("cloud"):
            R, p = T_world_camera[:3, :3], T_world_camera[:3, 3]
            scene = ObjectCloud(0, "scene", scene_camera.points @ R.T + p, scene_camera.normals @ R.T,
                                scene_camera.pixel_index, 1.0, "world")
            objects = []
            for k in np.unique(labels[labels >= 0]):
                sel = labels == k
                if sel.sum() >= self.cfg.perception.min_object_points:
                    objects.append(ObjectCloud(int(k) + 1, "object", scene.points[sel], scene.normals[sel],
                                               scene.pixel_index[sel], 1.0, "world"))
        seed = self.cfg.candidates.seed if seed is None else seed
        camera_world = T_world_camera[:3, 3]
        workspace = self.cfg.perception.workspace if workspace is None else workspace
        objects = restrict_targets(objects, workspace, None, None, self.cfg.perception.min_object_points)
        best, tolerant, cands, found = self._grasp_objects(scene, objects, None, timer, seed, camera_world,
                                                           None if viewpoint is None else camera_world,
                                                           workspace=workspace)
        timer.finish()
        return PipelineResult(best, cands, objects, None, scene, timer.wall, tolerant, cpu_s=timer.cpu, **found)


UP_WORLD = np.array([0.0, 0.0, 1.0])


def scene_support(points_world: np.ndarray, cfg: Config, seed: int, camera_world: np.ndarray,
                  table_height: float | None = None) -> SupportPlane | None:
    """The support plane of a world-frame scene cloud (K,3), found once per frame and shared by
    every stage: up is world +z, cfg.perception's table settings, only points near `table_height`
    (world z, m) where the depth was calibrated against it (mrgpd.depth_scale), RANSAC draws from
    the candidates' support stream of `seed`. None with cfg.candidates.table_remove off."""
    if not cfg.candidates.table_remove:
        return None
    p = cfg.perception
    return find_support_plane(points_world, support_rng(seed), p.table_distance, p.table_min_fraction,
                              camera_world, UP_WORLD, table_height)


def restrict_targets(objects: list[ObjectCloud], workspace, exclude: np.ndarray | None,
                     shape: tuple[int, int] | None, min_points: int = 1) -> list[ObjectCloud]:
    """The object clouds without their points outside the `workspace` box [xmin, ymin, zmin, xmax,
    ymax, zmax] (world frame, m; None: no box) or on `exclude` pixels ((H,W) bool of an image of
    `shape`; None: none). What is left with fewer than `min_points` points is no target; the scene cloud, the
    obstacles, is untouched."""
    if workspace is None and exclude is None:
        return objects
    if exclude is not None:
        exclude = np.asarray(exclude, bool)
        if shape is not None and exclude.shape != tuple(shape):
            raise InputError(f"exclude mask: size {exclude.shape[1]}x{exclude.shape[0]} differs from the "
                             f"{shape[1]}x{shape[0]} depth image")
        exclude = exclude.reshape(-1)
    out = []
    for o in objects:
        keep = np.ones(len(o.points), bool)
        if workspace is not None:
            box = np.asarray(workspace, dtype=np.float64)
            keep &= crop_workspace(o.points, box[:3], box[3:])
        if exclude is not None:
            pix = o.pixel_index
            keep &= ~((pix >= 0) & exclude[np.maximum(pix, 0)])
        if keep.all():
            out.append(o)
        elif keep.sum() >= max(1, min_points):
            out.append(ObjectCloud(o.instance_id, o.label, o.points[keep],
                                   None if o.normals is None else o.normals[keep], o.pixel_index[keep], o.score,
                                   o.frame))
    return out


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

    def plan(self, frame: RGBDFrame, target=None, frame_out: str = "world", masks=None,
             labels: dict[int, str] | None = None) -> GraspSet:
        """Best grasp per target object; `frame_out` 'world' or 'camera'. `masks`: another
        segmenter's masks instead of ours, an `InstanceMasks` or an (H,W) instance-id image
        (0 = background) with `labels` {instance id: class}. `tool_poses` gives the result as
        the flange (or another hand frame) a planner moves."""
        if masks is not None and not isinstance(masks, InstanceMasks):
            ids = np.asarray(masks)
            if ids.ndim != 2 or ids.dtype.kind not in "iu":
                raise InputError(f"masks: expected InstanceMasks or an (H,W) integer id image, got "
                                 f"{ids.dtype} {ids.shape}")
            masks = InstanceMasks.from_id_image(ids, labels)
        frame = frame_in_world(frame)
        grasps = self.pipeline.run(frame, target, masks=masks).grasps
        if frame_out == "camera":
            return grasps.transformed(invert(frame.T_world_camera), "camera")
        if frame_out != "world":
            raise InputError(f"frame: expected 'world' or 'camera', got {frame_out!r}")
        return grasps

    def tool_poses(self, grasps: GraspSet, pose: str = "flange") -> np.ndarray:
        """(N,4,4) the grasps as poses of hand frame `pose` (mrgpd.gripper.POSE_KINDS), in their frame."""
        return grasps.poses_as(pose, self.pipeline.gripper)
