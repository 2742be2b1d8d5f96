"""`mrgpd record`: render recorded RGB-D scenes with ground truth from the simulator."""
from __future__ import annotations

import time
from pathlib import Path

from ..config import MAX_SCENE_OBJECTS
from ..errors import InputError
from .common import OutputLock, check_output_path, check_scene_objects, check_seed, write_json


def add_arguments(parser) -> None:
    parser.add_argument("--out", required=True, help="output dataset folder (one scene folder per scene)")
    parser.add_argument("--scenes", type=int, default=20, help="number of scenes")
    parser.add_argument("--scene-type", choices=["pile", "packed"], default="pile")
    parser.add_argument("--objects", type=int, default=5, help=f"objects per scene (1 to {MAX_SCENE_OBJECTS})")
    parser.add_argument("--seed", type=int, default=0, help="base seed (scene i gets its own derived seed)")
    parser.add_argument("--split", default="train",
                        help="train | test | unseen | random_train, or several joined with '+'")
    parser.add_argument("--json", default=None, metavar="PATH", help="write a summary JSON here")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="local: here, one World; ray: Ray actors render the scenes (pip install -e '.[ray]')")
    parser.add_argument("--workers", type=int, default=1, help="with --backend ray: actors")
    parser.add_argument("--address", default=None,
                        help="with --backend ray: the cluster (auto, or HOST:PORT); default: a private local Ray")
    parser.add_argument("--resume", action="store_true",
                        help="keep the complete scenes already in --out (a killed run) and record the rest")


def run(args, cfg) -> int:
    from ..sim.record import record_scenes

    check_seed(args.seed)
    if args.backend != "ray" and (args.address or args.workers != 1):
        raise InputError("--address and --workers: only with --backend ray")
    check_scene_objects(args.objects)
    check_output_path(args.out, "--out", folder=True)
    check_output_path(args.json, "--json")
    render_frames = None
    if args.backend == "ray":
        from ..eval.backends import ray_recorded_frames

        def render_frames(indices):
            return ray_recorded_frames(cfg, indices, args.scene_type, args.objects, args.seed, args.split,
                                       args.workers, args.address)
    t0 = time.perf_counter()
    with OutputLock(args.out, "--out"):
        paths = record_scenes(args.out, args.scenes, args.scene_type, args.objects, args.seed, args.split, cfg,
                              resume=args.resume, render_frames=render_frames)
    seconds = time.perf_counter() - t0
    summary = {"out": str(Path(args.out)), "scenes": len(paths), "scene_type": args.scene_type,
               "objects": args.objects, "seed": args.seed, "split": args.split, "seconds": round(seconds, 3),
               "config": cfg.to_dict()}
    print(f"recorded {len(paths)} scenes to {args.out} in {seconds:.1f} s")
    if args.json:
        write_json(args.json, summary)
    return 0
