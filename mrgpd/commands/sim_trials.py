"""`mrgpd sim-trials`: the clutter-removal benchmark in PyBullet (CONTRACTS sections 4, 5)."""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import InputError
from ..progress import progress_bar
from .common import add_pipeline_arguments, apply_pipeline_arguments, parse_targets, sidecar_path, write_json


def add_arguments(p) -> None:
    p.add_argument("--scene-type", choices=("pile", "packed"), default="pile")
    p.add_argument("--objects", type=int, default=5)
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", required=True)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: a process pool here; ray: Ray actors (pip install -e '.[ray]')")
    p.add_argument("--address", default=None, help="with --backend ray: the cluster (auto, or HOST:PORT); "
                                                   "default: a private local Ray")
    add_pipeline_arguments(p)
    p.add_argument("--split", choices=("train", "test", "unseen"), default="test")
    p.add_argument("--target", default=None, help="a class, or a comma list giving the grasping order")
    p.add_argument("--vis3d-dir", default=None, metavar="DIR",
                   help="write each attempt's 3D view (self-contained HTML) into DIR")


def run(args, cfg) -> int:
    from ..eval.trials import TrialSpec, run_trials, summarize

    if args.rounds < 1 or args.objects < 1 or args.workers < 1:
        raise InputError("--rounds, --objects and --workers must be at least 1")
    if args.address and args.backend != "ray":
        raise InputError("--address: only with --backend ray")
    apply_pipeline_arguments(args, cfg)
    # The config written with the results must be the one that ran.
    cfg.sim.scene_type, cfg.sim.objects, cfg.sim.split = args.scene_type, args.objects, args.split
    spec = TrialSpec(args.scene_type, args.objects, args.split, target=parse_targets(args.target),
                     vis3d_dir=args.vis3d_dir)
    bar = progress_bar(args.rounds, "rounds", "round")
    attempts = run_trials(cfg, spec, args.rounds, args.seed, args.workers, progress=lambda _: bar.update(1),
                          backend=args.backend, address=args.address)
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
