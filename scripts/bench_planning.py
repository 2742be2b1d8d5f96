#!/usr/bin/env python
"""Planning time (segmentation to chosen grasp) per frame over recorded scenes, per stage.

    .venv/bin/python scripts/bench_planning.py DATASET [DATASET ...] [--limit 30] [--threads 2]
        [--segmenter maskrcnn|oracle|geometric] [--json runs/bench/planning.json] [--set KEY=VALUE ...]

Runs `GraspPipeline.run` on each scene once, after one warm-up frame, and prints the
median and 95th percentile of every stage and of the total, with the load average of
the machine during the run (the target of 1.5 s median is held against this number).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", nargs="+")
    ap.add_argument("--limit", type=int, default=30, help="scenes per dataset")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--segmenter", default=None, choices=("maskrcnn", "oracle", "geometric"))
    ap.add_argument("--json", default=str(REPO / "runs" / "bench" / "planning.json"))
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    a = ap.parse_args()
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

    from mrgpd import io
    from mrgpd.config import load_config, with_values
    from mrgpd.eval.offline import timing_summary
    from mrgpd.pipeline import GraspPipeline

    cfg = load_config(None, a.overrides)
    if a.segmenter:
        cfg = with_values(cfg, {"segmentation.kind": a.segmenter}, "--segmenter")
    cfg = with_values(cfg, {"runtime.threads": a.threads}, "--threads")  # the pipeline applies it
    scenes = [p for d in a.dataset for p in io.list_scenes(d)[:a.limit]]
    if not scenes:
        print("no scenes found", file=sys.stderr)
        return 2
    pipeline = GraspPipeline(cfg)
    pipeline.run(io.read_scene(scenes[0]))  # warm-up: lazy imports, first-call allocations
    times: dict[str, list[float]] = {}
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    for p in scenes:
        result = pipeline.run(io.read_scene(p))
        for k, v in result.timing_s.items():
            times.setdefault(k, []).append(v)
    wall = time.perf_counter() - t0
    load = max(load0, os.getloadavg()[0])
    doc = {"scenes": len(scenes), "segmenter": cfg.segmentation.kind, "threads": a.threads,
           "load_average": load, "wall_s": wall,
           "timing_s": timing_summary(times)}
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(doc, indent=1))
    print(f"{len(scenes)} scenes, segmenter {cfg.segmentation.kind}, {a.threads} threads, load average {load:.1f}")
    print(f"{'stage':<14}{'median s':>10}{'p95 s':>10}")
    for k, v in doc["timing_s"].items():
        print(f"{k:<14}{v['median']:>10.3f}{v['p95']:>10.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
