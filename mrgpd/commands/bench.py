"""`mrgpd bench grasp-stage --cloud FILE.pcd --samples 500 --json OUT [--gt FULL.pcd] [--repeats 5] [--threads 2]`.

Times the planner's point-cloud path on one cloud (camera frame, camera at the origin)
stage by stage, the way GPD's numbers in ../shared/bench/README.md are taken
(mrgpd.eval.grasp_stage says how our stages map onto GPD's). Each stage's time is the
median over `--repeats` runs; `total` is the median of the runs' totals. With `--gt`
(complete surfaces with outward normals, same frame) it also reports the fraction of
candidates that are antipodal and collision-free on the true geometry, and that
fraction among the 50 best-scored. Writes the JSON of docs/FORMATS.md and
`OUT.grasps.npz` (poses, widths, scores).
"""
from __future__ import annotations

import os
import resource
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..config import with_values
from ..errors import InputError
from .common import check_output_path, config_dict, sidecar_path, write_json


def add_arguments(p) -> None:
    p.add_argument("which", choices=("grasp-stage",), help="the benchmark to run")
    p.add_argument("--cloud", required=True, help=".pcd/.ply cloud, camera frame (camera at the origin), metres")
    p.add_argument("--samples", type=int, default=None, help="samples (default: candidates.num_samples)")
    p.add_argument("--json", required=True, help="where to write the result JSON")
    p.add_argument("--gt", default=None, help="complete surfaces with normals (same frame) to judge the grasps")
    p.add_argument("--repeats", type=int, default=5, help="runs to take the median of (default 5)")
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: runtime.threads)")
    p.add_argument("--viewpoint", default="0,0,0", metavar="X,Y,Z",
                   help="camera position in the cloud's frame, metres (default: the origin)")


def _set_threads(threads: int) -> None:
    """Thread counts for OpenMP (Open3D) and BLAS; must run before those libraries start."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(threads)


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _scorer(cfg):
    """(scorer, its name, the config it runs under): the configured scorer; the antipodal
    heuristic (and a note saying so, and scoring.kind antipodal) when the CNN's weights are not
    there yet."""
    from ..scoring import load_scorer

    if cfg.scoring.kind == "cnn" and not cfg.scoring.weights:
        from ..scoring.cnn import default_weights_path

        path = default_weights_path(cfg.descriptors.channels)
        if not Path(path).exists():
            cfg = with_values(cfg, {"scoring.kind": "antipodal"}, "bench")
            return load_scorer(cfg), f"antipodal heuristic on the observed cloud (no CNN weights at {path})", cfg
    return load_scorer(cfg), cfg.scoring.kind, cfg


def parse_viewpoint(text: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise InputError(f"--viewpoint: expected X,Y,Z in metres, got {text!r}")
    return v


# GPD's numbers on the reference cloud (../shared/bench/README.md, portable build, 2 threads).
GPD_REFERENCE = {"preprocess": 0.40, "candidates": 0.27, "descriptors": 2.70, "scoring": 7.00,
                 "total": 0.40 + 9.92, "gpd_total_excluding_preprocess": 9.92, "candidates_count": 1382,
                 "antipodal_fraction": 0.32, "peak_memory_mib": 254}


def run(args, cfg) -> int:
    from .. import io
    from ..eval.grasp_stage import STAGES, judge_on_truth, run_grasp_stage
    from ..pipeline import GraspPipeline

    if args.samples is not None:
        if args.samples < 1:
            raise InputError(f"--samples: expected a positive integer, got {args.samples}")
        cfg = with_values(cfg, {"candidates.num_samples": args.samples}, "--samples")
    if args.repeats < 1:
        raise InputError(f"--repeats: expected a positive integer, got {args.repeats}")
    threads = cfg.runtime.threads if args.threads is None else args.threads
    if threads < 1:
        raise InputError(f"--threads: expected a positive integer, got {threads}")
    viewpoint = parse_viewpoint(args.viewpoint)
    check_output_path(args.json, "--json")
    _set_threads(threads)
    cfg = with_values(cfg, {"runtime.threads": threads}, "--threads")
    gt = None
    if args.gt:  # read before any work: a bad file fails fast
        gt_points, _, gt_normals = io.read_cloud(args.gt)
        if gt_normals is None:
            raise InputError(f"{args.gt}: --gt needs a cloud with normals (normal_x normal_y normal_z)")
        gt = (gt_points, gt_normals)
    points, _, _ = io.read_cloud(args.cloud)
    scorer, scorer_name, cfg = _scorer(cfg)
    pipeline = GraspPipeline(cfg, scorer=scorer)
    peak_before = _peak_mib()

    runs = []
    for _ in tqdm(range(args.repeats), desc="bench grasp-stage", file=sys.stderr, leave=False):
        runs.append(run_grasp_stage(pipeline, points, viewpoint))
    last, grasps = runs[-1][0], runs[-1][1]
    timing = {k: float(np.median([r[2][k] for r in runs])) for k in STAGES + ("total",)}
    plane = last.table_plane
    doc = {
        "points": int(len(points)),
        "samples": int(last.num_samples),
        "candidates": int(len(grasps)),
        "timing_s": timing,
        "cpu_s": {k: float(np.median([r[3][k] for r in runs])) for k in STAGES + ("total",)},
        "timing_runs_s": [{k: round(v, 4) for k, v in r[2].items()} for r in runs],
        "counts": {"points_read": int(len(points)), "points_voxel": int(len(last.scene)),
                   "objects": len(last.objects),
                   "table_plane": None if plane is None else np.asarray(plane).tolist(),
                   "hypotheses": int(last.num_samples * cfg.candidates.num_orientations)},
        "scorer": scorer_name,
        "threads": threads,
        "repeats": args.repeats,
        "cloud": str(args.cloud),
        "viewpoint": viewpoint.tolist(),
        "load_average": list(os.getloadavg()),
    }
    if gt is not None:
        doc.update(judge_on_truth(grasps, gt[0], gt[1], pipeline.gripper, cfg, threads))
    doc["peak_memory_mib"] = _peak_mib()
    # What the libraries (Open3D, torch when the CNN scores) and the input take before any work.
    doc["peak_memory_before_work_mib"] = peak_before
    ref = GPD_REFERENCE
    doc["gpd_reference"] = ref
    doc["speedup_vs_gpd"] = {k: (ref[k] / timing[k] if k in ref and timing[k] > 0 else None)
                             for k in STAGES + ("total",)}
    doc["config"] = config_dict(cfg)
    write_json(args.json, doc)
    grasps.save_npz(sidecar_path(args.json, ".grasps.npz"))
    print(f"bench grasp-stage: {doc['candidates']} candidates from {doc['samples']} samples, "
          f"total {timing['total']:.3f} s (median of {args.repeats}), peak {doc['peak_memory_mib']:.0f} MiB"
          + (f", antipodal fraction {doc['antipodal_fraction']:.3f}, top-50 {doc['top50_antipodal_precision']:.3f}"
             if args.gt else ""))
    return 0
