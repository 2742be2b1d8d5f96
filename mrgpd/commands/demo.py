"""`mrgpd demo` (what `make demo` runs): a short clutter-removal trial with the shipped networks.

One packed round of the test-split objects (no network trained on them): render the
noisy view, segment with Mask R-CNN, sample, score and screen grasps, execute the best
in PyBullet, repeat until the table is clear or two grasps fail in a row. Prints every
attempt and the success rate, and writes a picture of the first view with its masks,
labels and chosen grasps.
"""
from __future__ import annotations

import time

from .common import (add_pipeline_arguments, apply_pipeline_arguments, check_output_path, check_seed, plan_of,
                     write_json)


def add_arguments(parser) -> None:
    parser.add_argument("--scene-type", choices=["pile", "packed"], default="packed")
    parser.add_argument("--objects", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--split", default="test", help="object split (default test)")
    add_pipeline_arguments(parser)
    parser.add_argument("--vis", default="out/demo.png", help="picture of the first view with masks and grasps")
    parser.add_argument("--json", default=None, metavar="PATH", help="write the results as JSON")


def run(args, cfg) -> int:
    from ..eval.trials import TrialSpec, run_round, summarize
    from ..pipeline import GraspPipeline
    from ..vis import draw_scene, save_rgb

    check_seed(args.seed)
    cfg = apply_pipeline_arguments(args, cfg)
    check_output_path(args.vis, "--vis")
    check_output_path(args.json, "--json")
    pipeline = GraspPipeline(cfg)
    first = {}

    def plan(frame):
        result = pipeline.run(frame)
        if not first:
            first["picture"] = draw_scene(frame, result.masks, result.grasps, pipeline.gripper, result.labels())
        return plan_of(result)

    t0 = time.perf_counter()
    spec = TrialSpec(args.scene_type, args.objects, args.split)
    attempts = run_round(cfg, spec, args.seed, plan)
    for a in attempts:
        print(f"  attempt {a['attempt']}: {a['label'] or '-':<10} {a['reason']:<20} "
              f"planning {a['planning_time_s']:.2f} s")
    summary = summarize(attempts, 1, cfg)
    if first:
        save_rgb(args.vis, first["picture"])
    print(f"success rate {summary['successes']}/{summary['attempts']} = {summary['success_rate']:.2f}, "
          f"declutter {summary['successes']}/{summary['objects_total']}, knocked out "
          f"{summary['objects_knocked_out']} ({args.scene_type}, {args.split} "
          f"split, seed {args.seed}, segmenter {cfg.segmentation.kind}, {time.perf_counter() - t0:.1f} s); "
          f"picture: {args.vis}")
    if args.json:
        write_json(args.json, dict(summary, attempts_list=attempts))
    return 0
