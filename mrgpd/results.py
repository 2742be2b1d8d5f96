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
    (mrgpd.candidates.depth_tolerance), and `guarded_overshoot` (m): how far past the pose a move
    that halts at its first contact may aim, to reach the object where the scene lies farther
    than measured (a plain Cartesian move goes to the pose)."""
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
    overshoot = None if all_grasps else result.grasps_guarded_overshoot
    for i, (entry, pre) in enumerate(zip(doc["grasps"], pregrasps.to_json_list())):
        entry["pregrasp"] = {"position": pre["position"], "quaternion_xyzw": pre["quaternion_xyzw"]}
        entry["approach_distance"] = float(approach_distance)
        entry["depth_tolerant"] = None if tolerant is None else bool(tolerant[i])
        entry["guarded_overshoot"] = None if overshoot is None else round(float(overshoot[i]), 4)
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
    a JSON whose `grasps` are moveit_msgs/Grasp messages (moveit; with `collision_objects`,
    moveit_msgs/CollisionObjects in the world frame) or whose `header` and `grasps` are a
    gpd_ros/GraspConfigList (gpd), headers naming cfg.output's frame ids, `grasp_info`
    (mrgpd.formats.grasp_info) beside them; or the (N,17) graspnet array. `pose` and `frame_out`
    as mrgpd.formats.resolve_output gives them."""
    if fmt == "mrgpd":
        return detect_document(result, T_world_camera, frame_out, all_grasps, pose, gripper,
                               cfg.candidates.approach_distance)
    grasps = _output_grasps(result, T_world_camera, frame_out, all_grasps)
    if fmt == "graspnet":
        return formats.to_graspnet(grasps, gripper)
    doc = _document_head(result, T_world_camera, frame_out)
    doc.update(format=fmt, pose=pose)
    T_out_world = invert(T_world_camera) if frame_out == "camera" else np.eye(4)
    fid = formats.frame_id_of(frame_out, cfg.output.world_frame_id, cfg.output.camera_frame_id)
    if fmt == "moveit":
        doc["grasps"] = formats.to_moveit(grasps, gripper, pose, T_out_world[:3, 2], cfg.candidates.approach_distance,
                                          cfg.sim.lift_height, cfg.sim.lift_vertical_above_deg, fid)
        plane = None if result.support is None or not result.support.found else result.support.plane
        doc["collision_objects"] = formats.collision_objects(result.objects, plane, cfg.output.world_frame_id)
    else:  # the document's `header` and `grasps`: a gpd_ros/GraspConfigList
        world = result.candidates if all_grasps else result.grasps
        samples = formats.nearest_object_points(world, result.objects) @ T_out_world[:3, :3].T + T_out_world[:3, 3]
        doc.update(formats.to_gpd_list(grasps, gripper, samples, fid))
    tolerant = None if all_grasps else result.grasps_depth_tolerant
    doc["grasp_info"] = formats.grasp_info(grasps, result.labels(), tolerant)
    return doc
