#!/usr/bin/env python3
"""Run `mrgpd bench grasp-stage` on the reference cloud and print our numbers beside GPD's.

    .venv/bin/python scripts/bench_grasp_stage.py [--cloud ../shared/bench/scene_cam.pcd]
        [--gt ../shared/bench/scene_full.pcd] [--json runs/bench/grasp_stage.json]
        [--samples 500] [--repeats 5] [--threads 2] [--set KEY=VALUE ...]

GPD's numbers are those of ../shared/bench/README.md (portable build, 2 threads).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared" / "bench"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cloud", default=str(SHARED / "scene_cam.pcd"))
    ap.add_argument("--gt", default=str(SHARED / "scene_full.pcd"), help="'' to skip the ground-truth check")
    ap.add_argument("--json", default=str(REPO / "runs" / "bench" / "grasp_stage.json"))
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--viewpoint", default="0,0,0")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    a = ap.parse_args()

    sys.path.insert(0, str(REPO))
    from mrgpd.cli import main as mrgpd_main
    from mrgpd.commands.bench import GPD_REFERENCE

    argv = ["bench", "grasp-stage", "--cloud", a.cloud, "--samples", str(a.samples), "--json", a.json,
            "--repeats", str(a.repeats), "--threads", str(a.threads), "--viewpoint", a.viewpoint]
    if a.gt:
        argv += ["--gt", a.gt]
    for o in a.overrides:
        argv += ["--set", o]
    rc = mrgpd_main(argv)
    if rc:
        return rc
    doc = json.loads(Path(a.json).read_text())
    t, ref = doc["timing_s"], GPD_REFERENCE
    rows = [(k, t[k], ref[k]) for k in ("preprocess", "candidates", "descriptors", "scoring", "total")]
    print(f"\n{'stage':<14}{'mrgpd s':>10}{'GPD s':>10}{'GPD / mrgpd':>14}")
    for k, ours, gpd in rows:
        print(f"{k:<14}{ours:>10.3f}{gpd:>10.2f}{gpd / ours if ours > 0 else float('inf'):>13.1f}x")
    print(f"{'candidates':<14}{doc['candidates']:>10d}{ref['candidates_count']:>10d}"
          f"{doc['candidates'] / ref['candidates_count']:>13.2f}x")
    if "antipodal_fraction" in doc:
        print(f"{'antipodal frac':<14}{doc['antipodal_fraction']:>10.3f}{ref['antipodal_fraction']:>10.2f}"
              f"{doc['antipodal_fraction'] / ref['antipodal_fraction']:>13.2f}x   (ours: antipodal AND collision-free)")
        print(f"{'top-50 prec.':<14}{doc['top50_antipodal_precision']:>10.3f}{'-':>10}")
    print(f"{'peak MiB':<14}{doc['peak_memory_mib']:>10.0f}{ref['peak_memory_mib']:>10d}")
    print(f"scorer: {doc['scorer']}; {doc['repeats']} runs, {doc['threads']} threads, "
          f"load average {doc['load_average'][0]:.1f} during the run")
    return 0


if __name__ == "__main__":
    sys.exit(main())
