"""GPD's candidate generation end to end: sample -> local frames -> hand search ->
collision against the whole observed scene.

`scene_geometry` is what every object of a scene shares (the table plane, the points
above it as the hand search's obstacles with their KD-tree, the FCL collider);
`prepare_candidates` is GPD's preprocessing of one cloud (table removed, samples) and
`search_candidates` its candidate generation (frames, hand search, push, collision).
`scene_candidates` runs them for every object of a scene, the objects in parallel
threads, each from its own seeded stream; `generate_candidates` for one cloud. The
bench times the steps apart.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..config import CandidatesConfig, PerceptionConfig
from ..errors import InputError
from ..geometry import backed_off
from ..gripper import GripperGeometry
from ..parallel import map_in_threads
from ..support_plane import SupportPlane
from ..types import GraspSet, ObjectCloud
from .collision import SceneCollider, boxes_below_plane
from .hand_search import hand_search
from .local_frame import local_frames
from .sampling import above_plane, check_points, find_table_plane, sample_indices


@dataclass
class SceneGeometry:
    """The observed scene as every object's candidate search meets it (one frame, metres).

    points: (K,3) the whole observed scene.  support: the support-plane finding
    (mrgpd.support_plane; None with cfg.table_remove off). collider: the FCL check against
    points and table. Its points, those above the table, are also what the hand search
    pushes against (`obstacles`, with its KD-tree `obstacle_tree`).
    """

    points: np.ndarray
    support: SupportPlane | None
    collider: SceneCollider

    @property
    def table_plane(self) -> np.ndarray | None:
        """(4,) the plane every hand stays above: the support plane, or where it was refused the
        plane through the lowest observed points (`SupportPlane.floor`); None without either."""
        return None if self.support is None else self.support.floor

    @property
    def table_band(self) -> float | None:
        """m, points within this of `table_plane` are the table, not obstacles (None: no plane)."""
        return None if self.support is None else self.support.band

    @property
    def obstacles(self) -> np.ndarray:
        """(M,3) the scene points more than the table's band above it (all of them without a table)."""
        return self.collider.points

    @property
    def obstacle_tree(self) -> cKDTree | None:
        return self.collider.tree


def scene_geometry(scene_points: np.ndarray, cfg: CandidatesConfig, perception: PerceptionConfig,
                   rng: np.random.Generator, viewpoint: np.ndarray | None = None,
                   support: SupportPlane | None = None, up: np.ndarray | None = None) -> SceneGeometry:
    """Find the table (cfg.table_remove; the support plane of perception's table settings,
    RANSAC seeded from `rng`, unless the caller's `support` finding is given) and build the
    obstacle tree and the collider of `scene_points` (K,3). viewpoint: (3,) camera position in
    that frame, or None; up: (3,) the up axis, or None. Raises InputError for NaN points."""
    scene = check_points(scene_points, "scene_points")
    vp = None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64).reshape(3)
    if support is None and cfg.table_remove:
        support = find_table_plane(scene, perception, rng, vp, up)
    if not cfg.table_remove:
        support = None
    plane = None if support is None else support.floor
    band = perception.table_distance if support is None else support.band  # without a plane, unused
    # The collider keeps the points above the table, with their KD-tree: the obstacles too.
    return SceneGeometry(scene, support, SceneCollider(scene, plane, cfg.point_radius, band))


@dataclass
class CandidateInput:
    """What the hand search works on, all in the cloud's frame (metres).

    points/normals: (N,3) the sampled cloud (table removed). sample_index: (S,) into points.
    scene: the shared scene geometry (obstacles, table plane, collider).
    viewpoint: (3,) camera position or None.  frame, instance_id: from the input cloud.
    """

    points: np.ndarray
    normals: np.ndarray
    sample_index: np.ndarray
    scene: SceneGeometry
    viewpoint: np.ndarray | None
    frame: str
    instance_id: int


def prepare_candidates(cloud: ObjectCloud, scene: SceneGeometry, cfg: CandidatesConfig,
                       rng: np.random.Generator, viewpoint: np.ndarray | None = None) -> CandidateInput:
    """Validate, drop the table's points, draw cfg.num_samples samples from `rng`.

    cloud: the cloud to sample on (one object, or a whole scene with instance_id 0), with
    normals facing the camera. scene: `scene_geometry` of the whole observed scene in the
    same frame (of the cloud itself where there is no other). viewpoint: (3,) camera position
    in that frame, if known. Raises InputError for NaN points or missing normals.
    """
    points = check_points(cloud.points, "cloud.points")
    if cloud.normals is None:
        raise InputError("cloud.normals: missing; estimate them first (mrgpd.perception.estimate_normals)")
    normals = np.asarray(cloud.normals, dtype=np.float64)
    if normals.shape != points.shape or not np.all(np.isfinite(normals)):
        raise InputError(f"cloud.normals: expected {points.shape} finite values, got shape {normals.shape}")
    keep = above_plane(points, scene.table_plane, scene.table_band)
    points, normals = points[keep], normals[keep]
    idx = sample_indices(len(points), cfg.num_samples, rng)
    vp = None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64).reshape(3)
    return CandidateInput(points, normals, idx, scene, vp, cloud.frame, int(cloud.instance_id))


def search_candidates(inp: CandidateInput, gripper: GripperGeometry, cfg: CandidatesConfig,
                      workers: int = 1) -> GraspSet:
    """Frames at the samples, hand search against the scene's obstacles, then the FCL check
    against the whole scene, at the grasp and along the approach (cfg.approach_distance).
    workers: KD-tree query threads.
    Returns collision-free grasps (scores 0) in `inp.frame`."""
    if len(inp.sample_index) == 0:
        return GraspSet.empty(inp.frame)
    frames = local_frames(inp.points, inp.normals, inp.sample_index, cfg.frame_radius, cfg.axis_radius,
                          tree=cKDTree(inp.points), workers=workers)
    scene = inp.scene
    # An object alone on no table (nothing above the plane): its own points are the obstacles.
    obstacles, tree = (scene.obstacles, scene.obstacle_tree) if len(scene.obstacles) else (inp.points, None)
    hands = hand_search(frames, obstacles, gripper, cfg, tree=tree, table_plane=scene.table_plane,
                        viewpoint=inp.viewpoint)
    if len(hands) == 0:
        return GraspSet.empty(inp.frame)
    free = scene.collider.approach_free(hands.poses, gripper, cfg.approach_distance)
    if cfg.pregrasp_table_clearance > 0.0 and scene.table_plane is not None:
        free &= ~boxes_below_plane(backed_off(hands.poses, cfg.approach_distance), gripper, scene.table_plane,
                                   cfg.pregrasp_table_clearance)
    n = int(free.sum())
    return GraspSet(hands.poses[free], hands.widths[free], np.zeros(n), np.full(n, inp.instance_id, np.int64),
                    inp.frame)


def generate_candidates(cloud: ObjectCloud, scene_points: np.ndarray | None, gripper: GripperGeometry,
                        cfg: CandidatesConfig, perception: PerceptionConfig, rng: np.random.Generator,
                        viewpoint: np.ndarray | None = None, workers: int = 1) -> GraspSet:
    """Collision-free grasp candidates on one `cloud` against `scene_points` (K,3) (None: the
    cloud itself), poses `T_frame_grasp` in the cloud's frame, instance_ids = cloud.instance_id,
    scores 0. The table (perception's settings) is found from `rng`, then the samples drawn from it."""
    scene = scene_geometry(cloud.points if scene_points is None else scene_points, cfg, perception, rng, viewpoint)
    return search_candidates(prepare_candidates(cloud, scene, cfg, rng, viewpoint), gripper, cfg, workers)


def support_rng(seed: int) -> np.random.Generator:
    """The stream of `seed` the scene's support plane is found from (stream 0 of `scene_candidates`)."""
    return np.random.default_rng(np.random.SeedSequence(int(seed)).spawn(1)[0])


def seeded_scene_geometry(scene_points: np.ndarray, cfg: CandidatesConfig, perception: PerceptionConfig, seed: int,
                          viewpoint: np.ndarray | None = None, support: SupportPlane | None = None,
                          up: np.ndarray | None = None) -> SceneGeometry:
    """`scene_geometry` of (K,3) points with the table found from the first stream of `seed`
    (`support_rng`): the one `scene_candidates` uses for that seed. `support`: the scene's
    support plane when the caller found it already (the pipeline, which every stage shares)."""
    return scene_geometry(scene_points, cfg, perception, support_rng(seed), viewpoint, support=support, up=up)


def scene_candidates(objects: list[ObjectCloud], scene_points: np.ndarray, gripper: GripperGeometry,
                     cfg: CandidatesConfig, perception: PerceptionConfig, seed: int,
                     viewpoint: np.ndarray | None = None, threads: int = 1, frame: str = "world",
                     scene: SceneGeometry | None = None, counts: dict | None = None) -> GraspSet:
    """Candidates on every object of one scene, against the whole scene (K,3), in `frame`.

    The sample budget cfg.num_samples is the scene's (as GPD's), shared among the objects, at
    least cfg.min_samples_per_object each. The table is found once; each object draws its
    samples from its own stream of `seed` (SeedSequence children), so the result does not
    depend on `threads`, the number of objects searched at once (numpy and the KD-tree
    release the GIL). perception: the table's settings. scene: `seeded_scene_geometry` of these
    points and seed, when the caller needs it too (None: built here). counts: a dict that gets
    "samples", the samples drawn over all objects (None: not reported).
    """
    if counts is not None:
        counts["samples"] = 0
    if not objects:
        return GraspSet.empty(frame)
    # Stream 0 finds the table (seeded_scene_geometry), stream k + 1 samples object k.
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(len(objects) + 1)]
    if scene is None:
        scene = seeded_scene_geometry(scene_points, cfg, perception, seed, viewpoint)
    per_cfg = dataclasses.replace(cfg, num_samples=max(cfg.min_samples_per_object,
                                                       cfg.num_samples // len(objects)))

    # Largest objects first, so that the threads finish together; the result is in object order.
    order = np.argsort([-len(o.points) for o in objects], kind="stable")

    def one(j: int) -> tuple[GraspSet, int]:
        k = int(order[j])
        inp = prepare_candidates(objects[k], scene, per_cfg, streams[k + 1], viewpoint)
        return search_candidates(inp, gripper, per_cfg), len(inp.sample_index)

    parts = map_in_threads(one, len(objects), threads)
    if counts is not None:
        counts["samples"] = sum(n for _, n in parts)
    by_object = [parts[j][0] for j in np.argsort(order)]
    return GraspSet.concatenate(by_object, frame=frame)


class CandidateSampler:
    """The pipeline's candidate stage (GPD's `candidate/`): the scene's geometry (support plane and
    FCL collider, `seeded_scene_geometry`) and the collision-checked candidates on each object
    (`scene_candidates`), with the settings of cfg.candidates and cfg.perception."""

    def __init__(self, cfg: CandidatesConfig, perception: PerceptionConfig, gripper: GripperGeometry,
                 threads: int = 1) -> None:
        self.cfg, self.perception, self.gripper, self.threads = cfg, perception, gripper, max(1, threads)

    def scene_geometry(self, scene_points: np.ndarray, seed: int, viewpoint: np.ndarray | None,
                       support: SupportPlane | None = None, up: np.ndarray | None = None) -> SceneGeometry:
        """(K,3) scene points -> their `SceneGeometry` (table from `support` when given)."""
        return seeded_scene_geometry(scene_points, self.cfg, self.perception, seed, viewpoint, support=support, up=up)

    def sample(self, objects: list[ObjectCloud], scene: SceneGeometry, scene_points: np.ndarray, seed: int,
               viewpoint: np.ndarray | None, frame: str, counts: dict | None = None) -> GraspSet:
        """Candidates on every object of `objects`, checked against `scene`, in `frame`."""
        return scene_candidates(objects, scene_points, self.gripper, self.cfg, self.perception, seed, viewpoint,
                                threads=self.threads, frame=frame, scene=scene, counts=counts)
