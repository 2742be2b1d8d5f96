"""The documents of a pipeline result (docs/FORMATS.md, "detect JSON" and the output formats).

What `mrgpd detect` writes and the planner service answers, made in one place.
"""
from __future__ import annotations

import numpy as np

from . import formats
from .config import Config
from .geometry import backed_off, invert
from .types import GraspSet

DETECT_STAGES = ("segmentation", "cloud", "candidates", "descriptors", "scoring", "screening", "total")


def detect_document(result, T_world_camera: np.ndarray, frame_out: str, all_grasps: bool, pose: str = "grasp",
                    gripper=None, approach_distance: float = 0.05) -> dict:
    """The `detect` JSON of a `PipelineResult` (mrgpd.pipeline): the best grasp per target (every
    screened candidate when `all_grasps`), poses in `frame_out` ('world' or 'camera');
    T_world_camera (4,4) is the view's camera pose. `pose` names the hand frame the grasps'
    position and quaternion are of (mrgpd.gripper.POSE_KINDS; `gripper` places it). Each grasp
    also gives its pre-grasp, `approach_distance` m back along its approach (the corridor the
    planner checked free), and, for the best per target, `depth_tolerant`: whether the pose and
    that corridor stay free and hold the target at every range scale checked
    (mrgpd.candidates.depth_tolerance)."""
    grasps = _output_grasps(result, T_world_camera, frame_out, all_grasps)
    pregrasps = GraspSet(backed_off(grasps.poses, approach_distance), grasps.widths, grasps.scores,
                         grasps.instance_ids, grasps.frame)
    if pose != "grasp":
        grasps = GraspSet(grasps.poses_as(pose, gripper), grasps.widths, grasps.scores, grasps.instance_ids,
                          grasps.frame)
        pregrasps = GraspSet(pregrasps.poses_as(pose, gripper), grasps.widths, grasps.scores,
                             grasps.instance_ids, grasps.frame)
    doc = _document_head(result, T_world_camera, frame_out)
    doc["pose"] = pose
    doc["grasps"] = grasps.to_json_list(result.labels())
    tolerant = None if all_grasps else result.grasps_depth_tolerant
    for i, (entry, pre) in enumerate(zip(doc["grasps"], pregrasps.to_json_list())):
        entry["pregrasp"] = {"position": pre["position"], "quaternion_xyzw": pre["quaternion_xyzw"]}
        entry["approach_distance"] = float(approach_distance)
        entry["depth_tolerant"] = None if tolerant is None else bool(tolerant[i])
    return doc


def _output_grasps(result, T_world_camera: np.ndarray, frame_out: str, all_grasps: bool) -> GraspSet:
    grasps = result.candidates if all_grasps else result.grasps
    if frame_out == "camera":
        grasps = grasps.transformed(invert(T_world_camera), "camera")
    return grasps


def _document_head(result, T_world_camera: np.ndarray, frame_out: str) -> dict:
    return {
        "frame": frame_out,
        "T_world_camera": np.asarray(T_world_camera).tolist(),
        "timing_s": {k: float(result.timing_s.get(k, 0.0)) for k in DETECT_STAGES},
        "objects": [{"instance_id": int(o.instance_id), "label": o.label, "score": float(o.score),
                     "num_points": len(o)} for o in result.objects],
        "support_plane": None if result.support is None else result.support.to_json(),
        "depth_scale": result.depth_scale.to_json(),
    }


def output_document(result, T_world_camera: np.ndarray, frame_out: str, all_grasps: bool, fmt: str, pose: str,
                    gripper, cfg: Config) -> dict | np.ndarray:
    """A PipelineResult in output format `fmt` (mrgpd.formats.FORMATS): the detect JSON (mrgpd),
    a JSON with moveit_msgs/Grasp-shaped or GraspConfig-shaped `grasps` (moveit, gpd), or the
    (N,17) graspnet array. `pose` and `frame_out` as mrgpd.formats.resolve_output gives them."""
    if fmt == "mrgpd":
        return detect_document(result, T_world_camera, frame_out, all_grasps, pose, gripper,
                               cfg.candidates.approach_distance)
    grasps = _output_grasps(result, T_world_camera, frame_out, all_grasps)
    if fmt == "graspnet":
        return formats.to_graspnet(grasps, gripper)
    doc = _document_head(result, T_world_camera, frame_out)
    doc.update(format=fmt, pose=pose)
    T_out_world = invert(T_world_camera) if frame_out == "camera" else np.eye(4)
    if fmt == "moveit":
        doc["grasps"] = formats.to_moveit(grasps, gripper, pose, T_out_world[:3, 2], cfg.candidates.approach_distance,
                                          cfg.sim.lift_height, cfg.sim.lift_vertical_above_deg)
    else:
        world = result.candidates if all_grasps else result.grasps
        samples = formats.nearest_object_points(world, result.objects) @ T_out_world[:3, :3].T + T_out_world[:3, 3]
        doc["grasps"] = formats.to_gpd(grasps, gripper, samples)
    return doc
