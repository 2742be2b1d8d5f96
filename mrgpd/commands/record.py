"""`mrgpd record`: render recorded RGB-D scenes with ground truth from the simulator."""
from __future__ import annotations

import json
import time
from pathlib import Path


def add_arguments(parser) -> None:
    parser.add_argument("--out", required=True, help="output dataset folder (one scene folder per scene)")
    parser.add_argument("--scenes", type=int, default=20, help="number of scenes")
    parser.add_argument("--scene-type", choices=["pile", "packed"], default="pile")
    parser.add_argument("--objects", type=int, default=5, help="objects per scene")
    parser.add_argument("--seed", type=int, default=0, help="base seed (scene i gets its own derived seed)")
    parser.add_argument("--split", default="train",
                        help="train | test | unseen | random_train, or several joined with '+'")
    parser.add_argument("--json", default=None, metavar="PATH", help="write a summary JSON here")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="local: here, one World; ray: Ray actors render the scenes (pip install -e '.[ray]')")
    parser.add_argument("--workers", type=int, default=1, help="with --backend ray: actors")
    parser.add_argument("--address", default=None,
                        help="with --backend ray: the cluster (auto, or HOST:PORT); default: a private local Ray")


def run(args, cfg) -> int:
    from ..errors import InputError
    from ..sim.record import record_scenes

    if args.backend != "ray" and (args.address or args.workers != 1):
        raise InputError("--address and --workers: only with --backend ray")
    frames = None
    if args.backend == "ray":
        from ..eval.backends import ray_recorded_frames

        frames = ray_recorded_frames(cfg, args.scenes, args.scene_type, args.objects, args.seed, args.split,
                                     args.workers, args.address)
    t0 = time.perf_counter()
    try:
        paths = record_scenes(args.out, args.scenes, args.scene_type, args.objects, args.seed, args.split, cfg,
                              frames=frames)
    finally:
        if frames is not None:
            frames.close()  # the Ray session ends here, whatever happened
    seconds = time.perf_counter() - t0
    summary = {"out": str(Path(args.out)), "scenes": len(paths), "scene_type": args.scene_type,
               "objects": args.objects, "seed": args.seed, "split": args.split, "seconds": round(seconds, 3),
               "config": cfg.to_dict()}
    print(f"recorded {len(paths)} scenes to {args.out} in {seconds:.1f} s")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return 0
