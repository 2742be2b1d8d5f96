"""Offline evaluation over recorded RGB-D scenes.

Segmentation: COCO mask AP/AP50, precision and recall at IoU 0.5 (see
mrgpd.segmentation.metrics). Grasps, judged on the ground-truth meshes at their
true poses (never on the partial view):
- top1_success: share of scenes whose best grasp (highest score over all targets)
  is antipodal (friction cone cfg.candidates.friction_deg) and collision-free;
- collision_free: share of chosen grasps (best per target) that are collision-free;
- ap: GraspNet-style AP: for friction coefficients mu in 0.2, 0.4, ..., 1.2, the
  precision of the top-k scored candidates for k = 1..50 (missing grasps count as
  failures), averaged over k, mu and scenes; ap_by_friction: that AP of each mu alone
  (averaged over k and scenes).

Scenes without objects.json (real frames: no meshes) are judged on what the observation can
judge (`ObservedJudge`), per chosen grasp: its closing region holds one object (one id of
instances.png where the scene has one, else one cluster of the geometric segmentation); the
open hand is collision-free against every observed point and the support plane fitted to all
of the frame's depth; it is antipodal on the observed surface normals; no part of the hand is
below that plane. Mask metrics there are class-agnostic (a real frame's instances.png has no
classes). Each scene says which ground truth it had; nothing is counted that it cannot judge.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .. import io, vis
from ..candidates.antipodal import antipodal_test
from ..candidates.collision import SceneCollider, boxes_below_plane
from ..config import Config
from ..errors import InputError
from ..geometry import invert, project, transform_points, voxel_downsample
from ..perception import depth_to_points, estimate_normals
from ..segmentation.geometric import cluster_cloud
from ..segmentation.metrics import evaluate_segmentation, greedy_match, mask_iou
from ..support_plane import find_support_plane, frame_in_world
from ..types import GraspSet, InstanceMasks
from .ground_truth import GraspJudge, scene_ground_truth

FRICTION_COEFFICIENTS = (0.2, 0.4, 0.6, 0.8, 1.0, 1.2)
AP_TOP_K = 50


def precision_by_friction(judge: GraspJudge, ranked: GraspSet) -> np.ndarray:
    """(len(FRICTION_COEFFICIENTS),) the precision over k = 1..AP_TOP_K of candidates sorted best
    first, averaged over k, for each friction coefficient, judged by `judge` on the true geometry."""
    top = ranked[:AP_TOP_K]
    free = judge.collision_free(top)
    k = np.arange(1, AP_TOP_K + 1)
    aps = []
    for mu in FRICTION_COEFFICIENTS:
        ok = np.zeros(AP_TOP_K)
        if len(top):
            ok[:len(top)] = judge.antipodal(top, float(np.degrees(np.arctan(mu)))) & free
        aps.append(float(np.mean(np.cumsum(ok) / k)))
    return np.array(aps)


def average_precision(judge: GraspJudge, ranked: GraspSet) -> float:
    """GraspNet-style AP: precision_by_friction averaged over the friction coefficients."""
    return float(np.mean(precision_by_friction(judge, ranked)))


OBSERVED_VOXEL = 0.003          # m, the observation is thinned to one point per voxel for judging
ONE_OBJECT_SHARE = 0.8          # of the closing region's object points, this share must carry one id
MIN_CLOSING_POINTS = 10         # observed object points the closing region must hold to be judged "on"


class ObservedJudge:
    """Judges grasps against one frame's observation alone (no meshes), all in the world frame.

    The observed cloud is all of the frame's depth (no workspace crop), voxel-thinned, with
    normals towards the camera; its support plane is fitted to all of it
    (support_plane.find_support_plane, up = world +z). Point ids come from `frame.instances`
    where present ("instances"), else from clustering the points above the plane ("cluster").
    """

    def __init__(self, frame, gripper, cfg: Config) -> None:
        self.gripper, self.cfg = gripper, cfg
        points_camera, pixel_index = depth_to_points(frame)
        points = transform_points(frame.T_world_camera, points_camera)
        points, _, kept = voxel_downsample(points, OBSERVED_VOXEL)
        self.points, pixel_index = points, pixel_index[kept]
        camera = np.asarray(frame.T_world_camera)[:3, 3]
        c, p = cfg.candidates, cfg.perception
        self.support = find_support_plane(points, np.random.default_rng(0), p.table_distance, p.table_min_fraction,
                                          camera, np.array([0.0, 0.0, 1.0]))
        self.plane = self.support.floor
        self.normals = estimate_normals(points, camera, cfg.perception.normal_radius, cfg.perception.normal_max_nn,
                                        workers=1)
        if frame.instances is not None:
            self.ids_from = "instances"
            self.ids = frame.instances.reshape(-1)[pixel_index].astype(np.int64)
        else:
            self.ids_from = "cluster"
            self.ids = cluster_cloud(points, cfg.segmentation, p.table_distance, up=np.array([0.0, 0.0, 1.0]),
                                     viewpoint=camera, support=self.support) + 1  # 0 = no cluster
        above = np.ones(len(points), bool) if self.plane is None else \
            points @ self.plane[:3] + self.plane[3] > self.support.band
        self.object_points = above
        self.collider = SceneCollider(points, self.plane, c.point_radius, self.support.band)

    def judge(self, grasps: GraspSet) -> dict[str, np.ndarray]:
        """Per grasp (N,) bool: one_object, collision_free, antipodal, above_support; and
        antipodal_judged: whether the view shows surfaces facing both fingers in the closing
        region (at least cfg.candidates.antipodal_min_contacts points each): a single view
        rarely sees an object's far side, and "antipodal" counts only where it does."""
        n = len(grasps)
        if n == 0:
            return {k: np.zeros(0, bool) for k in ("one_object", "collision_free", "antipodal", "above_support",
                                                   "antipodal_judged")}
        poses = grasps.poses
        c = self.cfg.candidates
        obj = np.flatnonzero(self.object_points)
        one = np.zeros(n, bool)
        judged = np.zeros(n, bool)
        facing = np.cos(np.radians(60.0))
        if len(obj):
            tree = cKDTree(self.points[obj])
            half = self.gripper.closing_region_half_extents()
            for i in range(n):  # N is the handful of chosen grasps
                near = np.asarray(tree.query_ball_point(poses[i, :3, 3], float(np.linalg.norm(half))), np.int64)
                if len(near) == 0:
                    continue
                local = (self.points[obj[near]] - poses[i, :3, 3]) @ poses[i, :3, :3]
                inside = obj[near[np.all(np.abs(local) <= half, axis=1)]]
                if len(inside) < MIN_CLOSING_POINTS:
                    continue
                ny = self.normals[inside] @ poses[i, :3, 1]    # the closing axis: +y towards the right finger
                judged[i] = min(np.count_nonzero(ny > facing), np.count_nonzero(ny < -facing)) >= c.antipodal_min_contacts
                ids = self.ids[inside]
                top = np.bincount(ids).argmax()
                one[i] = top > 0 and np.mean(ids == top) >= ONE_OBJECT_SHARE
        res = antipodal_test(poses, self.points, self.normals, self.gripper, c.friction_deg,
                             c.antipodal_min_contacts, c.contact_thresh)
        return {"one_object": one, "collision_free": self.collider.collision_free(poses, self.gripper),
                "antipodal": res.antipodal,
                "above_support": ~boxes_below_plane(poses, self.gripper, self.plane, 0.0),
                "antipodal_judged": judged}


def timing_summary(timings: dict[str, list[float]]) -> dict:
    """{stage: {"median", "p95"}} in seconds, from each stage's list of per-frame times."""
    return {k: {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))} for k, v in timings.items()}


SEEN_DEPTH = 0.005      # m, a true surface sample at most this far behind the view's surface was seen


def visible(points_world: np.ndarray, frame, depth_noise_scale: float) -> np.ndarray:
    """(N,) bool: which world points the camera saw (z-buffer test against the frame's depth with
    its drawn range scale divided out): inside the image, and not behind the seen surface."""
    if len(points_world) == 0:
        return np.zeros(0, bool)
    pc = transform_points(invert(frame.T_world_camera), points_world)
    uv = project(pc, frame.intrinsics)
    u, v = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    H, W = frame.depth_m.shape
    inside = (pc[:, 2] > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    seen = np.zeros(len(pc), bool)
    d = frame.depth_m[v[inside], u[inside]] / depth_noise_scale
    seen[inside] = (d > 0) & (pc[inside, 2] <= d + SEEN_DEPTH)
    return seen


def chosen_collisions(judge, result, frame, rows, depth_noise_scale: float = 1.0) -> list[dict]:
    """For the chosen grasps `rows` that collide with the true scene: what the open hand goes into
    and how deep (m: into a box along its thinnest axis, so a finger's saturates at half its
    thickness plus the point radius, 6.5 mm on the Panda). `target` is the true instance the
    planner's target cloud mostly lies on; `seen` whether the camera saw any touched true surface
    (`visible`, with the view's drawn depth scale) or the hand goes into the table."""
    if len(rows) == 0:
        return []
    grasps = result.grasps[rows]
    contacts = judge.hand_contacts(grasps)
    clouds = {o.instance_id: o for o in result.objects}
    out = []
    for k, c in enumerate(contacts):
        target = 0
        cloud = clouds.get(int(grasps.instance_ids[k]))
        if cloud is not None and frame.instances is not None:
            pix = cloud.pixel_index[cloud.pixel_index >= 0]
            true_ids = frame.instances.reshape(-1)[pix]
            if len(true_ids):
                target = int(np.bincount(true_ids).argmax())
        seen = bool(visible(judge.points[c["index"]], frame, depth_noise_scale).any())
        depths = {"table": c["table"],
                  "target": c["points"].get(target, 0.0),
                  "neighbour": max([d for i, d in c["points"].items() if i != target], default=0.0)}
        out.append({"target_instance": target, "depth_m": depths, "seen": seen or c["table"] > 0})
    return out


def collision_summary(collisions: list[dict]) -> dict:
    """How many colliding chosen grasps go into each kind of thing, and how deep (median, max, mm)."""
    out = {"grasps": len(collisions), "seen": sum(c["seen"] for c in collisions)}
    for kind in ("table", "target", "neighbour"):
        d = [c["depth_m"][kind] for c in collisions if c["depth_m"][kind] > 0]
        out[kind] = {"grasps": len(d), "median_mm": float(np.median(d) * 1000) if d else None,
                     "max_mm": float(np.max(d) * 1000) if d else None}
    return out


class _Tally:
    """What the evaluation gathers over its scenes, and the evaluate JSON made of it."""

    def __init__(self) -> None:
        self.preds: list[InstanceMasks] = []
        self.gts: list[InstanceMasks] = []
        self.detect_preds: list[InstanceMasks] = []  # detect's masks: the segmenter's, completed
        self.class_names: set[str] = set()
        self.top1: list[bool] = []
        self.aps: list[float] = []
        self.aps_mu: list[np.ndarray] = []
        self.chosen_free: list[bool] = []
        self.cand_free: list[float] = []
        self.collisions: list[dict] = []
        self.observed: dict[str, list[bool]] = {}
        self.timings: dict[str, list[float]] = {}
        self.per_scene: list[dict] = []
        self.truth_kinds = {"meshes": 0, "instances": 0, "observation_only": 0}

    def add_masks(self, frame, predicted: InstanceMasks, detected: InstanceMasks | None = None) -> dict:
        """The frame's instances.png as ground truth for `predicted` (the segmenter's masks) and
        `detected` (detect's: those completed by the unexplained clusters; given for all scenes of
        a run or none); the scene's record fields: labelled instances and those a mask matches at
        IoU 0.5, any class."""
        labels = {o.instance_id: o.label for o in frame.objects}
        truth = InstanceMasks.from_id_image(frame.instances, labels)
        self.gts.append(truth)
        self.preds.append(predicted)
        self.class_names.update(labels.values())
        matched = greedy_match(mask_iou(predicted.masks, truth.masks), predicted.scores)
        rec = {"instances": len(truth), "matched": len(matched)}
        if detected is not None:
            self.detect_preds.append(detected)
            rec.update(detect_masks=len(detected),
                       detect_matched=len(greedy_match(mask_iou(detected.masks, truth.masks), detected.scores)))
        return rec

    def add_timing(self, timing_s: dict[str, float]) -> None:
        for k, v in timing_s.items():
            self.timings.setdefault(k, []).append(v)

    def judge_on_meshes(self, frame, result, gripper, cfg: Config, depth_noise_scale: float = 1.0) -> dict:
        """The chosen grasp and the candidates judged on the true meshes; the scene's record fields.
        `depth_noise_scale`: the view's drawn range scale (sim.json), for what the camera saw."""
        truth = scene_ground_truth(frame.objects, np.random.default_rng(0))
        judge = GraspJudge.of_scene(truth, gripper, cfg)
        best_ok = judge.success(result.grasps[:1])
        self.top1.append(bool(best_ok[0]) if len(best_ok) else False)
        self.aps_mu.append(precision_by_friction(judge, result.candidates))
        self.aps.append(float(np.mean(self.aps_mu[-1])))
        collisions = []
        if len(result.grasps):
            free = judge.collision_free(result.grasps)
            self.chosen_free.extend(free.tolist())
            collisions = chosen_collisions(judge, result, frame, np.flatnonzero(~free), depth_noise_scale)
            self.collisions.extend(collisions)
        if len(result.candidates):
            self.cand_free.append(float(judge.collision_free(result.candidates).mean()))
        return {"top1_success": self.top1[-1], "ap": self.aps[-1], "chosen_collisions": collisions}

    def judge_on_view(self, frame, result, gripper, cfg: Config) -> dict:
        """The chosen grasps judged on the observation (a frame without meshes); the record fields."""
        obs = ObservedJudge(frame, gripper, cfg)
        verdict = obs.judge(result.grasps)
        judged = verdict.pop("antipodal_judged")
        for k, v in verdict.items():  # antipodal only where the view can judge it
            self.observed.setdefault(k, []).extend((v[judged] if k == "antipodal" else v).tolist())
        self.observed.setdefault("antipodal_judged", []).extend(judged.tolist())
        if judged.any():
            self.observed.setdefault("all", []).extend(np.all(np.stack(list(verdict.values())), axis=0)[judged].tolist())
        return {"observed": {"ids_from": obs.ids_from, **{k: [bool(x) for x in v] for k, v in verdict.items()},
                             "antipodal_judged": [bool(x) for x in judged],
                             "positions": [[float(x) for x in p] for p in result.grasps.poses[:, :3, 3]],
                             "reference_plane": obs.support.to_json()}}

    def document(self) -> dict:
        seg = evaluate_segmentation(self.preds, self.gts, sorted(self.class_names)) if self.gts else {}
        detect = (evaluate_segmentation(self.detect_preds, self.gts, sorted(self.class_names))
                  if self.gts and len(self.detect_preds) == len(self.gts) else None)
        observed = self.observed
        return {
            "scenes": len(self.per_scene),
            "segmentation": seg,
            "detect_segmentation": detect,
            "grasps": {
                "top1_success": float(np.mean(self.top1)) if self.top1 else None,
                "ap": float(np.mean(self.aps)) if self.aps else None,
                "ap_by_friction": ({f"{mu:.1f}": float(v) for mu, v in zip(FRICTION_COEFFICIENTS,
                                                                          np.mean(self.aps_mu, axis=0))}
                                   if self.aps_mu else None),
                "collision_free": float(np.mean(self.chosen_free)) if self.chosen_free else None,
                "collision_free_candidates": float(np.mean(self.cand_free)) if self.cand_free else None,
                "chosen_collisions": collision_summary(self.collisions),
            },
            # Shares over the chosen grasps; "antipodal" and "all" over those whose antipodality the view can judge.
            "observed": {"chosen_grasps": len(observed.get("one_object", [])),
                         **{k: float(np.mean(v)) if v else None for k, v in observed.items()},
                         "counts": {k: int(np.sum(v)) for k, v in observed.items()}} if observed else None,
            "ground_truth": self.truth_kinds,
            "timing_s": timing_summary(self.timings),
            "per_scene": self.per_scene,
        }


def _segmentation_scene(path, frame, pipeline, tally: _Tally) -> None:
    if frame.instances is None:
        raise InputError(f"{path}: no instances.png, so no segmentation ground truth to evaluate against")
    t = time.perf_counter()
    masks = pipeline.segment(frame)
    tally.add_timing({"segmentation": time.perf_counter() - t})
    tally.per_scene.append({"scene": str(path), "objects": len(frame.objects), "found": len(masks),
                            **tally.add_masks(frame, masks)})


def _grasp_scene(path, frame, cfg: Config, pipeline, tally: _Tally, vis_dir) -> None:
    frame = frame_in_world(frame)
    result = pipeline.run(frame)
    tally.add_timing(result.timing_s)
    rec = {"scene": str(path), "objects": len(frame.objects), "found": len(result.objects),
           "grasps": len(result.grasps),
           "ground_truth": (["meshes"] if frame.objects else []) + (["instances"] if frame.instances is not None
                                                                    else []) or ["observation"],
           "support_plane": None if result.support is None else result.support.to_json(),
           "depth_scale": result.depth_scale.to_json()}
    tally.truth_kinds["meshes" if frame.objects else "instances" if frame.instances is not None
                      else "observation_only"] += 1
    if frame.instances is not None:
        masks = result.segmenter_masks()  # the network's masks: the metrics are of the segmenter
        empty = InstanceMasks.empty(*frame.depth_m.shape)
        rec.update(tally.add_masks(frame, masks if masks is not None else empty,
                                   result.masks if result.masks is not None else empty))
    if frame.objects:
        rec.update(tally.judge_on_meshes(frame, result, pipeline.gripper, cfg, _drawn_depth_scale(path)))
    else:
        rec.update(tally.judge_on_view(frame, result, pipeline.gripper, cfg))
    tally.per_scene.append(rec)
    if vis_dir is not None:
        name = f"{vis_dir}/{frame.name or len(tally.per_scene)}"
        vis.save_rgb(f"{name}.png", vis.draw_scene(frame, result.masks, result.grasps, pipeline.gripper,
                                                   result.labels()))
        from ..vis3d import write_vis3d  # lazy: trimesh (0.7 s), for --vis only
        write_vis3d(f"{name}.html", result, result.grasps, pipeline.gripper, frame, cfg, title=f"mrgpd: {frame.name}")


def _drawn_depth_scale(path) -> float:
    """The range scale `mrgpd record` drew for a scene's view (sim.json's depth_noise_scale); 1.0
    where the scene does not say (recorded before it was written, or not simulated)."""
    sim = Path(path) / "sim.json"
    try:
        doc = io.read_json(sim) if sim.is_file() else {}
    except InputError:
        return 1.0  # the judge only uses it to tell seen from unseen surfaces
    value = doc.get("depth_noise_scale", 1.0) if isinstance(doc, dict) else 1.0
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) and 0.5 < value < 2.0 else 1.0


def evaluate_scenes(scene_paths, cfg: Config, pipeline, vis_dir=None, progress=None,
                    grasps: bool = True) -> dict:
    """The evaluate JSON (docs/FORMATS.md) over recorded scene folders.

    grasps=False evaluates the segmentation alone (no grasp stage, no ground-truth meshes)."""
    tally = _Tally()
    for path in scene_paths:
        frame = io.read_configured_scene(path, cfg)
        if grasps:
            _grasp_scene(path, frame, cfg, pipeline, tally, vis_dir)
        else:
            _segmentation_scene(path, frame, pipeline, tally)
        if progress:
            progress()
    return tally.document()
