"""`mrgpd sim-trials`: the clutter-removal benchmark in PyBullet (docs/FORMATS.md).

Each finished round's attempts are appended to `OUT.attempts.jsonl` (flushed and fsync'ed) as
it finishes; the summary `OUT` is written atomically from that file at the end. A killed run
keeps its finished rounds: `--resume` runs only the rounds missing from the file. Two runs
writing one `--json` are refused (`OUT.lock`).
"""
from __future__ import annotations

import json
from pathlib import Path

from ..config import PROTOCOLS, load_config, with_values
from ..errors import InputError
from ..progress import progress_bar
from .common import (MAX_SEED, MAX_SEEDS, OutputLock, add_pipeline_arguments, apply_pipeline_arguments,
                     check_output_path, check_scene_objects, check_seed, parse_targets, pipeline_plan, sidecar_path,
                     write_json)


def add_arguments(p) -> None:
    p.add_argument("--scene-type", choices=("pile", "packed"), default="pile")
    p.add_argument("--objects", type=int, default=5)
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", default=None, metavar="A-B|A,B,..",
                   help="run --rounds rounds for each of these base seeds (e.g. 0-4, as GIGA) and report "
                        "each seed's rates with a 95%% binomial interval, and their mean and standard deviation")
    p.add_argument("--protocol", choices=PROTOCOLS, default=None,
                   help="sim.protocol: giga runs GIGA's clutter-removal protocol (configs/protocols/giga.yaml), "
                        "strict the executor that fails on any contact on the way in (configs/protocols/strict.yaml)")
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
    p.add_argument("--resume", action="store_true",
                   help="keep the rounds already in OUT.attempts.jsonl (a killed run) and run the rest")


def _run_params(seeds: list[int], cfg, spec) -> dict:
    """What must match for a resumed run to continue the same experiment (not --rounds or
    --workers, nor the runtime, training and output sections, which do not change results)."""
    config = cfg.to_dict()
    for section in ("runtime", "train_seg", "train_scorer", "output"):
        config.pop(section, None)
    return {"seed": seeds[0] if len(seeds) == 1 else seeds, "scene_type": spec.scene_type, "objects": spec.num_objects,
            "split": spec.split, "target": spec.target, "max_consecutive_failures": spec.max_consecutive_failures,
            "config": config}


def _check_resume(params_path: Path, params: dict, log, rounds: int, seeds: list[int]) -> None:
    from ..eval.trials import round_seed

    if params_path.exists():
        from ..io import read_json  # here: mrgpd.io loads OpenCV

        try:
            old = read_json(params_path)  # bounded, a regular file only: a FIFO or /dev/zero is refused
        except InputError as e:
            raise InputError(f"{e}; cannot tell which run --resume continues") from None
        old_config = old.get("config") if isinstance(old, dict) else None
        if not isinstance(old_config, dict):
            raise InputError(f"{params_path}: not the parameters of a sim-trials run (no 'config' object); "
                             "cannot tell which run --resume continues")
        old_sections = {s: v for s, v in old_config.items() if isinstance(v, dict)}  # a wrong one: all differ
        diff = sorted(k for k in params if k != "config" and old.get(k) != params[k])
        diff += sorted(f"config.{s}.{k}" for s, v in params["config"].items() if isinstance(v, dict)
                       for k in v if old_sections.get(s, {}).get(k) != v[k])
        # and the top-level values (the gripper)
        diff += sorted(f"config.{s}" for s, v in params["config"].items()
                       if not isinstance(v, dict) and old_config.get(s) != v)
        if diff:
            raise InputError(f"--resume: {log.path} was written by a run with other settings "
                             f"({', '.join(diff[:6])}{' ...' if len(diff) > 6 else ''} differ)")
    for (base, i), recs in log.rounds.items():
        base = seeds[0] if base is None else base
        if i >= rounds:
            raise InputError(f"--resume: {log.path} holds round {i}, beyond --rounds {rounds}")
        if base not in seeds or any(r.get("seed") != round_seed(base, i) for r in recs):
            raise InputError(f"--resume: {log.path} round {i} was run with another --seed")


def parse_seeds(text: str) -> list[int]:
    """'0-4' -> [0, 1, 2, 3, 4]; '0,3,7' -> [0, 3, 7]; at most MAX_SEEDS seeds, each 0 to MAX_SEED."""
    try:
        if "-" in text.strip().lstrip("-"):
            a, b = (int(v) for v in text.split("-", 1))
        else:
            a, b, seeds = None, None, [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        a, b, seeds = None, None, []
    if a is not None:
        if b - a + 1 > MAX_SEEDS:  # counted before the list is made: 0-100000000 would be gigabytes
            raise InputError(f"--seeds {text!r}: {b - a + 1} seeds, over the limit of {MAX_SEEDS}")
        seeds = list(range(a, b + 1))
    if not seeds or any(x < 0 for x in seeds) or len(set(seeds)) != len(seeds):
        raise InputError(f"--seeds {text!r}: expected A-B (A <= B) or a comma list of distinct seeds >= 0")
    if len(seeds) > MAX_SEEDS or max(seeds) > MAX_SEED:
        raise InputError(f"--seeds {text!r}: expected at most {MAX_SEEDS} seeds, each at most {MAX_SEED}")
    return seeds


def run(args, cfg) -> int:
    from ..eval.trials import AttemptsLog, TrialSpec, across_seeds, run_trials, summarize

    if args.rounds < 1 or args.workers < 1:
        raise InputError("--rounds and --workers must be at least 1")
    check_scene_objects(args.objects)
    if args.address and args.backend != "ray":
        raise InputError("--address: only with --backend ray")
    out = check_output_path(args.json, "--json")
    check_output_path(args.vis3d_dir, "--vis3d-dir", folder=True)
    if args.protocol:  # the preset goes under the config file and --set, as sim.protocol in them would
        cfg = load_config(args.config, [f"sim.protocol={args.protocol}"] + list(args.overrides))
    seeds = parse_seeds(args.seeds) if args.seeds else [check_seed(args.seed)]
    cfg = apply_pipeline_arguments(args, cfg)
    # The config written with the results must be the one that ran.
    cfg = with_values(cfg, {"sim.scene_type": args.scene_type, "sim.objects": args.objects, "sim.split": args.split},
                      "--scene-type/--objects/--split")
    spec = TrialSpec(args.scene_type, args.objects, args.split, target=parse_targets(args.target),
                     vis3d_dir=args.vis3d_dir)
    attempts_path = sidecar_path(out, ".attempts.jsonl")
    params_path = sidecar_path(out, ".params.json")
    params = _run_params(seeds, cfg, spec)
    with OutputLock(out, "--json"):
        if not args.resume:
            if attempts_path.exists() and attempts_path.stat().st_size and not out.exists():
                raise InputError(f"{attempts_path}: holds the attempts of an unfinished run; finish it with "
                                 "--resume, or delete the file to start again")
            out.unlink(missing_ok=True)  # a summary never sits beside another run's attempts
        log = AttemptsLog(attempts_path, resume=args.resume)
        try:
            if args.resume:
                _check_resume(params_path, params, log, args.rounds, seeds)

            from ..io import atomic_write_bytes

            atomic_write_bytes(params_path, json.dumps(params, indent=1).encode())
            bar = progress_bar(args.rounds * len(seeds), "rounds", "round", initial=len(log.rounds))
            for seed in seeds:
                done = {i for (base, i) in log.rounds if base in (seed, None)}

                def keep_round(i, records, seed=seed):  # each record says its base seed (--seeds)
                    for r in records:
                        r["base_seed"] = seed
                    log.append_round(i, records)

                run_trials(cfg, spec, args.rounds, seed, pipeline_plan, args.workers,
                           progress=lambda _: bar.update(1), skip_rounds=done, on_round=keep_round,
                           backend=args.backend, address=args.address)
            bar.close()
        finally:
            log.close()
        attempts = log.finish()
        per_seed = []
        for seed in seeds:
            one = summarize([r for r in attempts if r.get("base_seed", seed) == seed], args.rounds, cfg)
            one.pop("config")
            per_seed.append(dict(one, seed=seed))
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
