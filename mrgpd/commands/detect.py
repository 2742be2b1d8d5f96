"""`mrgpd detect INPUT --json OUT [--target CLASS[,CLASS...]] [--vis OUT.png] [--masks OUT.png] [--all]`."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import add_pipeline_arguments, apply_pipeline_arguments, detect_document, parse_targets, write_json


def add_arguments(p) -> None:
    p.add_argument("input", nargs="?", default=None,
                   help="a recorded scene folder or a .pcd/.ply cloud (camera frame, metres); "
                        "or give --color, --depth and --intrinsics instead")
    p.add_argument("--color", default=None, help="colour image (with --depth and --intrinsics, no scene folder)")
    p.add_argument("--depth", default=None, help="depth: 16-bit .png (depth_scale units), .npy or .exr (float metres)")
    p.add_argument("--intrinsics", default=None,
                   help="camera.json, Open3D's PinholeCameraIntrinsic JSON or a RealSense-style {fx, fy, ppx, ppy, "
                        "width, height} JSON")
    p.add_argument("--depth-scale", type=float, default=None, help="units per metre of a 16-bit depth (default: "
                   "the intrinsics file's, else 1000)")
    p.add_argument("--exclude-mask", default=None, help="PNG, same size as the depth: non-zero pixels are never "
                   "grasp targets (they stay obstacles)")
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
    files = [args.color, args.depth, args.intrinsics]
    if args.input is None and not all(files):
        raise InputError("detect: give a scene folder or cloud, or all of --color, --depth and --intrinsics")
    if args.input is not None and any(files):
        raise InputError("detect: give either a scene folder/cloud or --color/--depth/--intrinsics, not both")
    path = Path(args.input) if args.input is not None else Path(args.color)
    target = parse_targets(args.target)
    if args.input is not None and io.is_cloud_path(path):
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
        if args.input is not None:
            frame = io.read_scene(path)
        else:
            frame = io.read_rgbd_files(args.color, args.depth, args.intrinsics, args.depth_scale)
        exclude = None
        if args.exclude_mask:
            exclude = io.read_exclude_mask(args.exclude_mask, frame.shape)
        pipeline = GraspPipeline(cfg)
        result = pipeline.run(frame, target, exclude=exclude)
        T_world_camera = frame.T_world_camera
    doc = detect_document(result, T_world_camera, args.frame, args.all)
    if frame is not None:
        doc["world_frame"] = "support_plane" if frame.world_from_support else "camera.json"
    warning = None if result.support is None else result.support.warning()
    if warning:
        import sys
        print(f"{path}: {warning}", file=sys.stderr)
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
