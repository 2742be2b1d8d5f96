"""`mrgpd gen-grasp-data`: labelled grasp images from simulated scenes (train split only).

See mrgpd.graspdata for what a sample is and how it is labelled. Scenes run
in `--workers` processes; shards and summary.json are rewritten as scenes finish,
so an interrupted run leaves usable data.
"""
from __future__ import annotations

import multiprocessing as mp
import time

from ..config import with_values
from ..errors import InputError
from ..progress import progress_bar
from .common import check_output_path, check_seed, write_json


def add_arguments(parser) -> None:
    parser.add_argument("--out", required=True, help="output folder (e.g. data/grasps)")
    parser.add_argument("--scenes", type=int, default=200, help="number of scenes")
    parser.add_argument("--seed", type=int, default=0, help="base seed (scene i gets its own derived seed)")
    parser.add_argument("--per-class", type=int, default=40, help="samples of each class kept per scene")
    parser.add_argument("--max-candidates", type=int, default=600,
                        help="candidates labelled per scene (a random subset beyond this)")
    parser.add_argument("--execute", type=int, default=1,
                        help="grasps of each class per scene also executed in PyBullet")
    parser.add_argument("--samples", type=int, default=150, help="candidate samples per object (GPD samples)")
    parser.add_argument("--workers", type=int, default=1, help="scenes in parallel processes (or Ray actors)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="local: a process pool here; ray: Ray actors (pip install -e '.[ray]')")
    parser.add_argument("--address", default=None,
                        help="with --backend ray: the cluster (auto, or HOST:PORT); default: a private local Ray")
    parser.add_argument("--shard-size", type=int, default=4000, help="samples per shard file")
    parser.add_argument("--json", default=None, metavar="PATH", help="also write the summary JSON here")


def _one(job):
    cfg, seed, index, per_class, max_cands, execute, samples = job
    try:  # one thread per worker where torch is installed (the torch backend); none is needed
        import torch
        torch.set_num_threads(1)
    except ImportError:
        pass
    from ..graspdata import scene_samples  # lazy: it loads PyBullet and the stages, which the parser does not need

    return scene_samples(cfg, seed, index, per_class, max_cands, execute, samples)


def run(args, cfg) -> int:
    from ..graspdata import ShardWriter, agreement, write_summary

    check_seed(args.seed)
    for name in ("scenes", "per_class", "max_candidates", "samples", "workers", "shard_size"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')}: must be at least 1, got {getattr(args, name)}")
    if args.address and args.backend != "ray":
        raise InputError("--address: only with --backend ray")
    if args.execute < 0:
        raise InputError(f"--execute: must be at least 0, got {args.execute}")

    out = check_output_path(args.out, "--out", folder=True)
    check_output_path(args.json, "--json")
    if out.exists() and any(out.glob("shard_*.npz")):
        raise InputError(f"{out}: already holds shards; choose a new --out folder")
    # Varied viewpoints: the scorer must not learn one camera.
    cfg = with_values(cfg, {"camera.randomize_view": True, "sim.split": "train"}, "gen-grasp-data")
    writer = ShardWriter(out, args.shard_size)
    jobs = [(cfg, args.seed, i, args.per_class, args.max_candidates, args.execute, args.samples)
            for i in range(args.scenes)]
    physical: list = []
    counts = {"scenes": 0, "scenes_with_samples": 0, "candidates": 0, "candidate_positives": 0,
              "samples": 0, "positives": 0}
    t0 = time.perf_counter()

    def summary() -> dict:
        c = counts
        return {"out": str(out), "seed": args.seed, "split": "train", "samples_per_object": args.samples, **c,
                "candidate_positive_rate": c["candidate_positives"] / max(c["candidates"], 1),
                "label": "antipodal (GPD's test) and collision-free on the ground-truth meshes, registered to "
                         "the view's global depth scale (labels); as placed (labels_true)",
                "physical": agreement(physical, "geometric"),
                "physical_label_as_placed": agreement(physical, "geometric_true"),
                "shards": writer.shards,
                "seconds": round(time.perf_counter() - t0, 1), "config": cfg.to_dict()}

    ctx = mp.get_context("spawn")
    pool = ctx.Pool(args.workers) if args.workers > 1 and args.backend == "local" else None
    results = None
    try:
        if args.backend == "ray":
            from ..eval.backends import ray_map_unordered

            results = ray_map_unordered(_one, jobs, args.workers, args.address)
        else:
            results = pool.imap_unordered(_one, jobs) if pool else map(_one, jobs)
        bar = progress_bar(len(jobs), "scenes", "scene")
        for s in results:
            counts["scenes"] += 1
            counts["scenes_with_samples"] += int(len(s.labels) > 0)
            counts["candidates"] += s.candidates
            counts["candidate_positives"] += s.positives
            counts["samples"] += len(s.labels)
            counts["positives"] += int(s.labels.sum())
            physical.extend(s.physical)
            writer.add(s)
            bar.update(1)
            if counts["scenes"] % 10 == 0:
                write_summary(out, summary())
        writer.flush()
        bar.close()
    finally:
        if pool:
            pool.terminate()
        if hasattr(results, "close"):  # a Ray generator: its session ends here
            results.close()
    doc = summary()
    write_summary(out, doc)
    if args.json:
        write_json(args.json, doc)
    a = doc["physical"]
    print(f"{counts['samples']} samples ({counts['positives']} positive) from {counts['scenes']} scenes in "
          f"{writer.shards} shards under {out}; geometric-vs-physical agreement "
          f"{a.get('agreement', float('nan')):.3f} over {a['executed']} executed grasps")
    return 0
