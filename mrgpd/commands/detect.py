"""`mrgpd detect INPUT --json OUT [--target CLASS[,CLASS...]] [--vis OUT.png] [--masks OUT.png] [--all]
[--frame world|camera] [--pose grasp|flange|tcp|gpd|graspnet] [--format mrgpd|moveit|graspnet|gpd]
[--world-frame-id FRAME] [--camera-frame-id FRAME] [--gripper NAME|FILE.yaml]
[--masks-in instances.png [--labels labels.json]]`."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ..config import with_values
from ..errors import InputError
from ..formats import FORMATS
from ..gripper import POSE_KINDS
from ..results import output_document
from ..support_plane import frame_in_world
from .common import add_pipeline_arguments, apply_pipeline_arguments, check_output_path, parse_targets, write_json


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
    p.add_argument("--json", "--out", dest="json", required=True,
                   help="where to write the result (JSON; a .npy for --format graspnet)")
    p.add_argument("--target", default=None, help="grasp only this class; a comma list gives the grasping order")
    p.add_argument("--vis", default=None, help="write a picture of masks, labels and chosen grasps")
    p.add_argument("--masks", default=None, help="write the predicted instance ids as a 16-bit PNG")
    p.add_argument("--all", action="store_true", help="every screened candidate, not only the best per target")
    p.add_argument("--frame", choices=("world", "camera"), default=None,
                   help="frame of the output poses (default world; camera for --format graspnet)")
    p.add_argument("--pose", choices=POSE_KINDS, default=None,
                   help="the hand frame each pose is of: grasp (ours, default), flange (the link a planner "
                        "moves; default for moveit), tcp, gpd (GPD's hand base), graspnet (approach along x)")
    p.add_argument("--format", choices=FORMATS, default="mrgpd", dest="out_format",
                   help="mrgpd (our JSON), moveit (moveit_msgs/Grasp messages as JSON), graspnet ((N,17) .npy), "
                        "gpd (gpd_ros GraspConfigList-shaped JSON)")
    p.add_argument("--world-frame-id", default=None, metavar="FRAME",
                   help="the ROS TF name of the world frame in moveit/gpd headers (key output.world_frame_id, "
                        "default world)")
    p.add_argument("--camera-frame-id", default=None, metavar="FRAME",
                   help="the ROS TF name of the camera's optical frame in moveit/gpd headers (key "
                        "output.camera_frame_id, default camera)")
    p.add_argument("--masks-in", default=None, metavar="INSTANCES.png",
                   help="instance masks from another segmenter (8/16-bit id PNG, 0 = background) instead of ours")
    p.add_argument("--labels", default=None, metavar="LABELS.json",
                   help='classes of --masks-in ids: {"1": "mug", ...} or objects.json\'s list')
    p.add_argument("--vis3d", default=None, metavar="OUT.html|OUT.glb",
                   help="a 3D view: one self-contained HTML page (viewer inside) or a binary glTF")
    add_pipeline_arguments(p)


def run(args, cfg) -> int:
    from .. import formats, io
    from ..pipeline import GraspPipeline

    cfg = apply_pipeline_arguments(args, cfg)
    for flag, key in (("world_frame_id", "output.world_frame_id"), ("camera_frame_id", "output.camera_frame_id")):
        value = getattr(args, flag)
        if value is not None:
            flag = "--" + flag.replace("_", "-")
            cfg = with_values(cfg, {key: formats.check_frame_id(value, flag)}, flag)
    files = [args.color, args.depth, args.intrinsics]
    if args.input is None and not all(files):
        raise InputError("detect: give a scene folder or cloud, or all of --color, --depth and --intrinsics")
    if args.input is not None and any(files):
        raise InputError("detect: give either a scene folder/cloud or --color/--depth/--intrinsics, not both")
    path = Path(args.input) if args.input is not None else Path(args.color)
    target = parse_targets(args.target)
    for flag in ("json", "vis", "masks", "vis3d"):  # before any work: not after minutes of it
        check_output_path(getattr(args, flag), f"--{flag}")
    pose, frame_out = formats.resolve_output(args.out_format, args.pose, args.frame)
    if args.out_format == "graspnet" and Path(args.json).suffix != ".npy":
        raise InputError(f"--json {args.json}: --format graspnet writes a .npy array; name the file *.npy")
    if args.labels and not args.masks_in:
        raise InputError("--labels: gives the classes of --masks-in; pass that too")
    if args.vis3d and Path(args.vis3d).suffix.lower() not in (".html", ".glb"):
        raise InputError(f"--vis3d {args.vis3d}: expected a .html or .glb file name")
    if args.input is not None and io.is_cloud_path(path):
        if args.masks_in:
            raise InputError(f"--masks-in: {path} is a point cloud; instance masks need an RGB-D scene")
        if args.masks:
            raise InputError(f"--masks: {path} is a point cloud; instance masks need an RGB-D scene")
        if args.vis:
            raise InputError(f"--vis: {path} is a point cloud; the picture needs an RGB-D scene")
        points, _, _ = io.read_cloud(path)
        io.check_cloud_scale(points, str(path))
        cfg = with_values(cfg, {"segmentation.kind": "geometric"}, str(path))  # a cloud: no Mask R-CNN
        pipeline = GraspPipeline(cfg)
        result = pipeline.run_cloud(points, target=target)
        T_world_camera = np.eye(4)
        frame = None
    else:
        if args.input is not None:
            frame = io.read_configured_scene(path, cfg)
        else:
            frame = io.read_rgbd_files(args.color, args.depth, args.intrinsics, args.depth_scale,
                                       cfg.runtime.max_image_pixels)
        frame = frame_in_world(frame)
        exclude = None
        if args.exclude_mask:
            exclude = io.read_exclude_mask(args.exclude_mask, frame.shape, cfg.runtime.max_image_pixels)
        masks_in = io.read_instance_masks(args.masks_in, args.labels, frame.shape) if args.masks_in else None
        pipeline = GraspPipeline(cfg)
        result = pipeline.run(frame, target, masks=masks_in, exclude=exclude)
        T_world_camera = frame.T_world_camera
    for warning in (None if result.support is None else result.support.warning(), result.depth_scale.warning):
        if warning:
            print(f"{path}: {warning}", file=sys.stderr)
    doc = output_document(result, T_world_camera, frame_out, args.all, args.out_format, pose, pipeline.gripper, cfg)
    if args.out_format == "graspnet":
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        io.atomic_write_bytes(Path(args.json), formats.graspnet_bytes(doc))
        n = len(doc)
    else:
        if frame is not None:
            doc["world_frame"] = "support_plane" if frame.world_from_support else "camera.json"
        doc["input"] = str(path)
        doc["config"] = cfg.to_dict()
        write_json(args.json, doc)
        n = len(doc["grasps"])
    if args.masks and frame is not None:
        from .. import vis
        vis.save_png16(args.masks, result.masks.to_id_image())
    if args.vis and frame is not None:
        from .. import vis
        vis.save_rgb(args.vis, vis.draw_scene(frame, result.masks, result.grasps, pipeline.gripper,
                                              result.labels()))
    if args.vis3d:
        from ..vis3d import write_vis3d
        write_vis3d(args.vis3d, result, result.candidates if args.all else result.grasps, pipeline.gripper, frame,
                    cfg, title=f"mrgpd: {path.name}")
    print(f"{path}: {len(result.objects)} objects, {n} grasps, {result.timing_s['total']:.2f} s -> {args.json}")
    return 0
