"""`mrgpd sim-trials`: the clutter-removal benchmark in PyBullet (docs/FORMATS.md).

Each finished round's attempts are appended to `OUT.attempts.jsonl` (flushed and fsync'ed) as
it finishes; the summary `OUT` is written atomically from that file at the end. A killed run
keeps its finished rounds: `--resume` runs only the rounds missing from the file. Two runs
writing one `--json` are refused (`OUT.lock`).
"""
from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..progress import progress_bar
from .common import (OutputLock, add_pipeline_arguments, apply_pipeline_arguments, check_output_path,
                     parse_targets, pipeline_plan, sidecar_path, write_json)
from .record import MAX_OBJECTS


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
    p.add_argument("--resume", action="store_true",
                   help="keep the rounds already in OUT.attempts.jsonl (a killed run) and run the rest")


def _run_params(args, cfg, spec) -> dict:
    """What must match for a resumed run to continue the same experiment (not --rounds or
    --workers, nor runtime settings, which do not change results)."""
    config = cfg.to_dict()
    config.pop("runtime", None)
    return {"seed": args.seed, "scene_type": spec.scene_type, "objects": spec.num_objects, "split": spec.split,
            "target": spec.target, "max_consecutive_failures": spec.max_consecutive_failures, "config": config}


def _check_resume(params_path: Path, params: dict, log, rounds: int, seed: int) -> None:
    import json

    from ..eval.trials import round_seed

    if params_path.exists():
        try:
            old = json.loads(params_path.read_text())
        except ValueError:
            raise InputError(f"{params_path}: unreadable; cannot tell which run --resume continues") from None
        diff = sorted(k for k in params if k != "config" and old.get(k) != params[k])
        diff += sorted(f"config.{s}.{k}" for s, v in params["config"].items() if isinstance(v, dict)
                       for k in v if old.get("config", {}).get(s, {}).get(k) != v[k])
        if diff:
            raise InputError(f"--resume: {log.path} was written by a run with other settings "
                             f"({', '.join(diff[:6])}{' ...' if len(diff) > 6 else ''} differ)")
    for i, recs in log.rounds.items():
        if i >= rounds:
            raise InputError(f"--resume: {log.path} holds round {i}, beyond --rounds {rounds}")
        if any(r.get("seed") != round_seed(seed, i) for r in recs):
            raise InputError(f"--resume: {log.path} round {i} was run with another --seed")


def run(args, cfg) -> int:
    from ..eval.trials import AttemptsLog, TrialSpec, run_trials, summarize

    if args.rounds < 1 or args.objects < 1 or args.workers < 1:
        raise InputError("--rounds, --objects and --workers must be at least 1")
    if args.address and args.backend != "ray":
        raise InputError("--address: only with --backend ray")
    if args.objects > MAX_OBJECTS:
        raise InputError(f"--objects {args.objects}: at most {MAX_OBJECTS} objects fit the workspace")
    out = check_output_path(args.json, "--json")
    apply_pipeline_arguments(args, cfg)
    # The config written with the results must be the one that ran.
    cfg.sim.scene_type, cfg.sim.objects, cfg.sim.split = args.scene_type, args.objects, args.split
    spec = TrialSpec(args.scene_type, args.objects, args.split, target=parse_targets(args.target),
                     vis3d_dir=args.vis3d_dir)
    attempts_path = sidecar_path(out, ".attempts.jsonl")
    params_path = sidecar_path(out, ".params.json")
    params = _run_params(args, cfg, spec)
    with OutputLock(out, "--json"):
        if not args.resume:
            if attempts_path.exists() and attempts_path.stat().st_size and not out.exists():
                raise InputError(f"{attempts_path}: holds the attempts of an unfinished run; finish it with "
                                 "--resume, or delete the file to start again")
            out.unlink(missing_ok=True)  # a summary never sits beside another run's attempts
        log = AttemptsLog(attempts_path, resume=args.resume)
        try:
            if args.resume:
                _check_resume(params_path, params, log, args.rounds, args.seed)
            import json

            from ..io import atomic_write_bytes

            atomic_write_bytes(params_path, json.dumps(params, indent=1).encode())
            done = set(log.rounds)
            bar = progress_bar(args.rounds, "rounds", "round", initial=len(done))
            run_trials(cfg, spec, args.rounds, args.seed, pipeline_plan, args.workers, progress=lambda _: bar.update(1),
                       skip_rounds=done, on_round=log.append_round, backend=args.backend,
                       address=args.address)
            bar.close()
        finally:
            log.close()
        attempts = log.finish()
        summary = summarize(attempts, args.rounds, cfg)
        summary.update(scene_type=args.scene_type, split=args.split, seed=args.seed,
                       segmenter=cfg.segmentation.kind, screening=cfg.screening.enabled)
        write_json(out, summary)
    print(f"{'rounds':>8} {'attempts':>8} {'success':>8} {'declutter':>9} {'plan s (median)':>15}")
    pt = summary["planning_time_s"]["median"]
    print(f"{summary['rounds']:>8} {summary['attempts']:>8} {summary['success_rate']:>8.3f} "
          f"{summary['declutter_rate']:>9.3f} {pt if pt is None else round(pt, 3):>15}")
    return 0
