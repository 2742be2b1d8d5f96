"""`mrgpd sim-trials`: the clutter-removal benchmark in PyBullet (docs/FORMATS.md)."""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import InputError
from .common import (add_pipeline_arguments, apply_pipeline_arguments, parse_targets, pipeline_plan, sidecar_path,
                     write_json)


def add_arguments(p) -> None:
    p.add_argument("--scene-type", choices=("pile", "packed"), default="pile")
    p.add_argument("--objects", type=int, default=5)
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", required=True)
    p.add_argument("--workers", type=int, default=1)
    add_pipeline_arguments(p)
    p.add_argument("--split", choices=("train", "test", "unseen"), default="test")
    p.add_argument("--target", default=None, help="a class, or a comma list giving the grasping order")


def run(args, cfg) -> int:
    from tqdm import tqdm

    from ..eval.trials import TrialSpec, run_trials, summarize

    if args.rounds < 1 or args.objects < 1 or args.workers < 1:
        raise InputError("--rounds, --objects and --workers must be at least 1")
    apply_pipeline_arguments(args, cfg)
    # The config written with the results must be the one that ran.
    cfg.sim.scene_type, cfg.sim.objects, cfg.sim.split = args.scene_type, args.objects, args.split
    spec = TrialSpec(args.scene_type, args.objects, args.split, target=parse_targets(args.target))
    bar = tqdm(total=args.rounds, desc="rounds", unit="round")
    attempts = run_trials(cfg, spec, args.rounds, args.seed, pipeline_plan, args.workers,
                          progress=lambda _: bar.update(1))
    bar.close()
    summary = summarize(attempts, args.rounds, cfg)
    summary.update(scene_type=args.scene_type, split=args.split, seed=args.seed,
                   segmenter=cfg.segmentation.kind, screening=cfg.screening.enabled)
    out = Path(args.json)
    write_json(out, summary)
    with open(sidecar_path(out, ".attempts.jsonl"), "w") as f:
        for r in attempts:
            f.write(json.dumps(r) + "\n")
    print(f"{'rounds':>8} {'attempts':>8} {'success':>8} {'declutter':>9} {'plan s (median)':>15}")
    pt = summary["planning_time_s"]["median"]
    print(f"{summary['rounds']:>8} {summary['attempts']:>8} {summary['success_rate']:>8.3f} "
          f"{summary['declutter_rate']:>9.3f} {pt if pt is None else round(pt, 3):>15}")
    return 0
