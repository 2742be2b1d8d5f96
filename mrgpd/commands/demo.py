"""`mrgpd demo` (what `make demo` runs, until the full pipeline lands): a packed scene, a
ground-truth top-down grasp on each object computed from its mesh, executed in PyBullet and
scored. Prints the success rate and writes a picture of the scene."""
from __future__ import annotations

import json
import time
from pathlib import Path


def add_arguments(parser) -> None:
    parser.add_argument("--scene-type", choices=["pile", "packed"], default="packed")
    parser.add_argument("--objects", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--split", default="test", help="object split (default test)")
    parser.add_argument("--vis", default="out/demo.png", help="picture of the scene with objects and grasps")
    parser.add_argument("--json", default=None, metavar="PATH", help="write the results as JSON")


def run(args, cfg) -> int:
    import numpy as np

    from ..sim import World, top_down_grasp
    from ..types import GraspSet, InstanceMasks
    from ..vis import draw_scene, save_rgb

    t0 = time.perf_counter()
    with World(cfg, args.seed) as world:
        objects = world.reset_scene(args.scene_type, args.objects, args.split)
        frame = world.render()
        labels = {o.instance_id: o.label for o in objects}
        planned = [top_down_grasp(world.object_mesh(o.instance_id), world.gripper) for o in objects]
        grasps = GraspSet(np.array([T for T, _ in planned]).reshape(-1, 4, 4), [w for _, w in planned],
                          np.ones(len(planned)), [o.instance_id for o in objects])
        masks = InstanceMasks.from_id_image(frame.instances, labels)
        save_rgb(args.vis, draw_scene(frame, masks, grasps, world.gripper, labels))
        attempts = []
        for o in objects:
            # Re-plan on the object's current pose: earlier grasps may have nudged it.
            T, width = top_down_grasp(world.object_mesh(o.instance_id), world.gripper)
            outcome = world.execute_grasp(T, width)
            attempts.append({"instance_id": o.instance_id, "label": o.label, **outcome.to_dict()})
            print(f"  {o.instance_id}: {o.label:<10} {outcome.reason}")
    successes = sum(a["success"] for a in attempts)
    rate = successes / len(attempts) if attempts else 0.0
    seconds = time.perf_counter() - t0
    print(f"success rate {successes}/{len(attempts)} = {rate:.2f} ({args.scene_type}, {args.split} split, "
          f"seed {args.seed}, {seconds:.1f} s); picture: {args.vis}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"attempts": attempts, "successes": successes,
                                               "success_rate": rate, "seconds": seconds,
                                               "config": cfg.to_dict()}, indent=1))
    return 0
