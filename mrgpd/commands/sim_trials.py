"""`mrgpd sim-trials`: the clutter-removal benchmark in PyBullet (CONTRACTS sections 4, 5)."""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import InputError
from .common import add_pipeline_arguments, apply_pipeline_arguments, parse_targets, sidecar_path, write_json


def add_arguments(p) -> None:
    p.add_argument("--scene-type", choices=("pile", "packed"), default="pile")
    p.add_argument("--objects", type=int, default=5)
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", default=None, metavar="A-B|A,B,..",
                   help="run --rounds rounds for each of these base seeds (e.g. 0-4, as GIGA) and report "
                        "each seed's rates with a 95%% binomial interval, and their mean and standard deviation")
    p.add_argument("--protocol", choices=("mrgpd", "giga"), default=None,
                   help="sim.protocol: giga runs GIGA's clutter-removal protocol (configs/protocols/giga.yaml)")
    p.add_argument("--json", required=True)
    p.add_argument("--workers", type=int, default=1)
    add_pipeline_arguments(p)
    p.add_argument("--split", choices=("train", "test", "unseen"), default="test")
    p.add_argument("--target", default=None, help="a class, or a comma list giving the grasping order")


def parse_seeds(text: str) -> list[int]:
    """'0-4' -> [0, 1, 2, 3, 4]; '0,3,7' -> [0, 3, 7]."""
    try:
        if "-" in text.strip().lstrip("-"):
            a, b = text.split("-", 1)
            seeds = list(range(int(a), int(b) + 1))
        else:
            seeds = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        seeds = []
    if not seeds or any(x < 0 for x in seeds) or len(set(seeds)) != len(seeds):
        raise InputError(f"--seeds {text!r}: expected A-B (A <= B) or a comma list of distinct seeds >= 0")
    return seeds


def run(args, cfg) -> int:
    from tqdm import tqdm

    from ..config import load_config
    from ..eval.trials import TrialSpec, across_seeds, run_trials, summarize

    if args.rounds < 1 or args.objects < 1 or args.workers < 1:
        raise InputError("--rounds, --objects and --workers must be at least 1")
    if args.protocol:  # the preset goes under the config file and --set, as sim.protocol in them would
        cfg = load_config(args.config, [f"sim.protocol={args.protocol}"] + list(args.overrides))
    seeds = parse_seeds(args.seeds) if args.seeds else [args.seed]
    apply_pipeline_arguments(args, cfg)
    # The config written with the results must be the one that ran.
    cfg.sim.scene_type, cfg.sim.objects, cfg.sim.split = args.scene_type, args.objects, args.split
    spec = TrialSpec(args.scene_type, args.objects, args.split, target=parse_targets(args.target))
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=args.rounds * len(seeds), desc="rounds", unit="round")
    attempts, per_seed = [], []
    # Each round's records go to the attempts file as the round ends, so a long run's finished
    # rounds are on disk before the summary is.
    with open(sidecar_path(out, ".attempts.jsonl"), "w") as log:
        for seed in seeds:
            def progress(records, seed=seed):
                for r in records:
                    r["base_seed"] = seed
                    log.write(json.dumps(r) + "\n")
                log.flush()
                bar.update(1)

            done = run_trials(cfg, spec, args.rounds, seed, args.workers, progress=progress)
            attempts += done
            one = summarize(done, args.rounds, cfg)
            one.pop("config")
            per_seed.append(dict(one, seed=seed))
    bar.close()
    summary = summarize(attempts, args.rounds * len(seeds), cfg)
    summary.update(scene_type=args.scene_type, split=args.split, seed=seeds[0] if len(seeds) == 1 else seeds,
                   segmenter=cfg.segmentation.kind, screening=cfg.screening.enabled, protocol=cfg.sim.protocol)
    if len(seeds) > 1:
        summary["per_seed"] = per_seed
        summary["across_seeds"] = across_seeds(per_seed)
    write_json(out, summary)
    print(f"{'seed':>6} {'rounds':>7} {'attempts':>8} {'success':>8} {'95% interval':>14} {'declutter':>9} "
          f"{'knocked out':>11} {'plan s (median)':>15}")
    for row in (per_seed if len(seeds) > 1 else []) + [dict(summary, seed="all")]:
        pt, ci = row["planning_time_s"]["median"], row["success_rate_ci95"]
        ci_text = "-" if ci is None else f"{ci[0]:.3f}-{ci[1]:.3f}"
        print(f"{row['seed']:>6} {row['rounds']:>7} {row['attempts']:>8} {row['success_rate']:>8.3f} {ci_text:>14} "
              f"{row['declutter_rate']:>9.3f} {row['objects_knocked_out']:>11} "
              f"{pt if pt is None else round(pt, 3):>15}")
    if len(seeds) > 1:
        a = summary["across_seeds"]
        print(f"over {len(seeds)} seeds (mean +- sd): success {a['success_rate']['mean']:.3f} +- "
              f"{a['success_rate']['std']:.3f}, declutter {a['declutter_rate']['mean']:.3f} +- "
              f"{a['declutter_rate']['std']:.3f}")
    return 0
