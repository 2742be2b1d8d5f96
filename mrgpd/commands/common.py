"""Pieces the subcommands share: JSON output, the detect result document, target parsing."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..config import Config
from ..types import GraspSet


def add_pipeline_arguments(p) -> None:
    """--segmenter and --no-screening: the stage choices detect, evaluate, sim-trials and demo share."""
    p.add_argument("--segmenter", choices=("maskrcnn", "oracle", "geometric"), default=None,
                   help="segmentation.kind for this run (default from the config: maskrcnn)")
    p.add_argument("--no-screening", action="store_true", help="assign grasps to the nearest object instead")
    add_gripper_argument(p)


def add_gripper_argument(p) -> None:
    p.add_argument("--gripper", default=None, metavar="NAME|FILE.yaml",
                   help="the hand (sim.gripper): a preset of configs/gripper (panda, robotiq_2f85, "
                        "robotiq_2f140, generic) or a gripper YAML file")


def apply_gripper_argument(args, cfg: Config) -> None:
    """--gripper into sim.gripper, checked now (a bad file is a one-line error before any work)."""
    if getattr(args, "gripper", None):
        from ..gripper import GripperGeometry

        GripperGeometry.load(args.gripper)
        cfg.sim.gripper = args.gripper


def apply_pipeline_arguments(args, cfg: Config) -> None:
    if args.segmenter:
        cfg.segmentation.kind = args.segmenter
    if args.no_screening:
        cfg.screening.enabled = False
    apply_gripper_argument(args, cfg)


def parse_targets(text: str | None):
    """'mug' -> 'mug'; 'mug,bowl' -> ['mug', 'bowl'] (a grasping order); None -> None."""
    if not text:
        return None
    parts = [t.strip() for t in text.split(",") if t.strip()]
    return parts[0] if len(parts) == 1 else parts


def sidecar_path(json_out: str | Path, suffix: str) -> Path:
    """CONTRACTS' `OUT<suffix>` beside a JSON result: r.json -> r<suffix> (e.g. r.attempts.jsonl)."""
    p = Path(json_out)
    return p.with_name((p.stem if p.suffix == ".json" else p.name) + suffix)


def write_json(path: str | Path, doc: dict) -> Path:
    """Write JSON atomically (a reader never sees half a file)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    from ..io import atomic_write_bytes

    atomic_write_bytes(p, json.dumps(doc, indent=1).encode())
    return p


def detect_document(result, T_world_camera: np.ndarray, frame_out: str, all_grasps: bool, pose: str = "grasp",
                    gripper=None) -> dict:
    """The `detect` JSON of CONTRACTS section 5 from a PipelineResult; `pose` names the hand frame
    the grasps' position and quaternion are of (mrgpd.gripper.POSE_KINDS; `gripper` places it)."""
    grasps = _output_grasps(result, T_world_camera, frame_out, all_grasps)
    if pose != "grasp":
        grasps = GraspSet(grasps.poses_as(pose, gripper), grasps.widths, grasps.scores, grasps.instance_ids,
                          grasps.frame)
    doc = _document_head(result, T_world_camera, frame_out)
    doc["pose"] = pose
    doc["grasps"] = grasps.to_json_list(result.labels())
    return doc


def _output_grasps(result, T_world_camera: np.ndarray, frame_out: str, all_grasps: bool) -> GraspSet:
    from ..geometry import invert

    grasps = result.candidates if all_grasps else result.grasps
    if frame_out == "camera":
        grasps = grasps.transformed(invert(T_world_camera), "camera")
    return grasps


def _document_head(result, T_world_camera: np.ndarray, frame_out: str) -> dict:
    timing = {k: float(result.timing_s.get(k, 0.0)) for k in
              ("segmentation", "cloud", "candidates", "descriptors", "scoring", "screening", "total")}
    return {
        "frame": frame_out,
        "T_world_camera": np.asarray(T_world_camera).tolist(),
        "timing_s": timing,
        "objects": [{"instance_id": int(o.instance_id), "label": o.label, "score": float(o.score),
                     "num_points": len(o)} for o in result.objects],
    }


def output_document(result, T_world_camera: np.ndarray, frame_out: str, all_grasps: bool, fmt: str, pose: str,
                    gripper, cfg: Config) -> dict | np.ndarray:
    """A PipelineResult in output format `fmt` (mrgpd.formats.FORMATS): the detect JSON (mrgpd),
    a JSON with moveit_msgs/Grasp-shaped or GraspConfig-shaped `grasps` (moveit, gpd), or the
    (N,17) graspnet array. `pose` and `frame_out` as mrgpd.formats.resolve_output gives them."""
    from .. import formats
    from ..geometry import invert

    if fmt == "mrgpd":
        return detect_document(result, T_world_camera, frame_out, all_grasps, pose, gripper)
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


def config_dict(cfg: Config) -> dict:
    return cfg.to_dict()
