"""`mrgpd detect INPUT --json OUT [--target CLASS[,CLASS...]] [--vis OUT.png] [--masks OUT.png] [--all]`."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..results import detect_document
from .common import add_pipeline_arguments, apply_pipeline_arguments, parse_targets, write_json


def add_arguments(p) -> None:
    p.add_argument("input", help="a recorded scene folder or a .pcd/.ply cloud (camera frame, metres)")
    p.add_argument("--json", required=True, help="where to write the result JSON")
    p.add_argument("--target", default=None, help="grasp only this class; a comma list gives the grasping order")
    p.add_argument("--vis", default=None, help="write a picture of masks, labels and chosen grasps")
    p.add_argument("--masks", default=None, help="write the predicted instance ids as a 16-bit PNG")
    p.add_argument("--all", action="store_true", help="every screened candidate, not only the best per target")
    p.add_argument("--frame", choices=("world", "camera"), default="world", help="frame of the output poses")
    add_pipeline_arguments(p)


def run(args, cfg) -> int:
    from .. import io
    from ..pipeline import GraspPipeline

    apply_pipeline_arguments(args, cfg)
    path = Path(args.input)
    target = parse_targets(args.target)
    if io.is_cloud_path(path):
        if args.masks:
            raise InputError(f"--masks: {path} is a point cloud; instance masks need an RGB-D scene")
        if args.vis:
            raise InputError(f"--vis: {path} is a point cloud; the picture needs an RGB-D scene")
        points, _, _ = io.read_cloud(path)
        cfg.segmentation.kind = "geometric"
        pipeline = GraspPipeline(cfg)
        result = pipeline.run_cloud(points, target=target)
        T_world_camera = np.eye(4)
        frame = None
    else:
        frame = io.read_scene(path)
        pipeline = GraspPipeline(cfg)
        result = pipeline.run(frame, target)
        T_world_camera = frame.T_world_camera
    doc = detect_document(result, T_world_camera, args.frame, args.all)
    doc["input"] = str(path)
    doc["config"] = cfg.to_dict()
    write_json(args.json, doc)
    if args.masks and frame is not None:
        from .. import vis
        vis.save_png16(args.masks, result.masks.to_id_image())
    if args.vis and frame is not None:
        from .. import vis
        vis.save_rgb(args.vis, vis.draw_scene(frame, result.masks, result.grasps, pipeline.gripper,
                                              result.labels()))
    n = len(doc["grasps"])
    print(f"{path}: {len(result.objects)} objects, {n} grasps, {doc['timing_s']['total']:.2f} s -> {args.json}")
    return 0
