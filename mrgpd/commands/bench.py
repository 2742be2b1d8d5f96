"""`mrgpd bench grasp-stage --cloud FILE.pcd --samples 500 --json OUT [--gt FULL.pcd] [--repeats 5] [--threads 2]`.

Times the grasp stage on one cloud (camera frame, camera at the origin) the way
GPD's numbers in ../shared/bench/README.md are taken: preprocess (voxels, normals,
table plane, sampling), candidates (frames, hand search, push, FCL collision),
grasp images of all candidates, scoring of all candidates. Each stage's time is the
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
import time
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import config_dict, sidecar_path, write_json

STAGES = ("preprocess", "candidates", "descriptors", "scoring")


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
    """The configured scorer; the antipodal heuristic (and a note saying so) when the CNN's
    weights are not there yet."""
    from ..scoring import load_scorer

    if cfg.scoring.kind == "cnn" and not cfg.scoring.weights:
        from ..scoring.cnn import default_weights_path

        path = default_weights_path(cfg.descriptors.channels)
        if not Path(path).exists():
            cfg.scoring.kind = "antipodal"
            return load_scorer(cfg), f"antipodal heuristic on the observed cloud (no CNN weights at {path})"
    return load_scorer(cfg), cfg.scoring.kind


class _Clock:
    """`with clock(name):` records wall (perf_counter) and process CPU seconds of a stage. The
    CPU time (all threads) tells what the stage costs when other jobs share the cores."""

    def __init__(self, wall: dict, cpu: dict) -> None:
        self.wall, self.cpu, self.name = wall, cpu, None

    def __call__(self, name: str) -> "_Clock":
        self.name = name
        return self

    def __enter__(self) -> None:
        self.t0, self.c0 = time.perf_counter(), time.process_time()

    def __exit__(self, *exc) -> None:
        self.wall[self.name] = time.perf_counter() - self.t0
        self.cpu[self.name] = time.process_time() - self.c0


def parse_viewpoint(text: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in text.split(",")])
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise InputError(f"--viewpoint: expected X,Y,Z in metres, got {text!r}")
    return v


def run_once(points_camera: np.ndarray, cfg, gripper, scorer, threads: int, seed: int,
             viewpoint: np.ndarray | None = None) -> dict:
    """One timed pass of the grasp stage on a cloud seen from `viewpoint` (3,) (default the
    origin). Returns the stage times (s), the cloud, the candidate input and the scored candidates."""
    from ..candidates import prepare_candidates, search_candidates
    from ..perception import points_to_cloud

    viewpoint = np.zeros(3) if viewpoint is None else viewpoint
    times, cpu = {}, {}
    clock = _Clock(times, cpu)
    with clock("preprocess"):
        cloud = points_to_cloud(points_camera, viewpoint, cfg.perception, "camera")
        inp = prepare_candidates(cloud, None, cfg.candidates, np.random.default_rng(seed), viewpoint)
    with clock("candidates"):
        grasps = search_candidates(inp, gripper, cfg.candidates, workers=threads)
    with clock("descriptors"):
        images = None
        if len(grasps):
            from ..descriptors.grasp_images import grasp_images

            images = grasp_images(cloud.points, cloud.normals, grasps, gripper, cfg.descriptors.image_size,
                                  cfg.descriptors.channels, viewpoint=viewpoint, dtype=np.uint8)
    with clock("scoring"):
        scores = scorer.score(images, grasps=grasps, cloud=cloud) if len(grasps) else np.zeros(0)
    times["total"] = sum(times[k] for k in STAGES)
    cpu["total"] = sum(cpu[k] for k in STAGES)
    times["cpu"] = cpu
    return {"times": times, "cloud": cloud, "input": inp, "grasps": grasps.with_scores(scores)}


def judge_on_truth(grasps, gt_path: str, gripper, cfg, threads: int) -> dict:
    """Antipodal (cfg.candidates friction cone and contacts) and collision-free (open hand vs
    every true surface point, the table included) on the complete geometry."""
    from .. import io
    from ..candidates import SceneCollider, antipodal_test

    points, _, normals = io.read_cloud(gt_path)
    if normals is None:
        raise InputError(f"{gt_path}: --gt needs a cloud with normals (normal_x normal_y normal_z)")
    c = cfg.candidates
    if len(grasps) == 0:
        return {"antipodal_fraction": 0.0, "top50_antipodal_precision": 0.0, "gt_points": len(points)}
    ap = antipodal_test(grasps.poses, points, normals, gripper, c.friction_deg, c.antipodal_min_contacts,
                        c.contact_thresh, workers=threads)
    # Dense true surfaces: a collision is a true surface point inside a finger or the palm.
    free = SceneCollider(points, None, 0.0, workers=threads).collision_free(grasps.poses, gripper)
    good = ap.antipodal & free
    top = np.argsort(-grasps.scores, kind="stable")[:50]
    return {"antipodal_fraction": float(good.mean()), "top50_antipodal_precision": float(good[top].mean()),
            "gt_points": int(len(points)), "gt_antipodal_only_fraction": float(ap.antipodal.mean()),
            "gt_collision_free_fraction": float(free.mean()), "gt_good": int(good.sum()),
            "top50_count": int(len(top))}


# GPD's numbers on the reference cloud (../shared/bench/README.md, portable build, 2 threads).
GPD_REFERENCE = {"preprocess": 0.40, "candidates": 0.27, "descriptors": 2.70, "scoring": 7.00,
                 "total": 0.40 + 9.92, "gpd_total_excluding_preprocess": 9.92, "candidates_count": 1382,
                 "antipodal_fraction": 0.32, "peak_memory_mib": 254}


def run(args, cfg) -> int:
    from tqdm import tqdm

    from .. import io
    from ..gripper import GripperGeometry

    if args.samples is not None:
        if args.samples < 1:
            raise InputError(f"--samples: expected a positive integer, got {args.samples}")
        cfg.candidates.num_samples = args.samples
    if args.repeats < 1:
        raise InputError(f"--repeats: expected a positive integer, got {args.repeats}")
    threads = cfg.runtime.threads if args.threads is None else args.threads
    if threads < 1:
        raise InputError(f"--threads: expected a positive integer, got {threads}")
    viewpoint = parse_viewpoint(args.viewpoint)
    _set_threads(threads)
    points, _, _ = io.read_cloud(args.cloud)
    gripper = GripperGeometry.load(cfg.sim.gripper)
    scorer, scorer_name = _scorer(cfg)
    if "torch" in sys.modules:  # only a CNN scorer brings torch in (about 600 MiB resident by itself)
        sys.modules["torch"].set_num_threads(threads)
    peak_before = _peak_mib()

    runs = []
    for _ in tqdm(range(args.repeats), desc="bench grasp-stage", file=sys.stderr, leave=False):
        runs.append(run_once(points, cfg, gripper, scorer, threads, cfg.candidates.seed, viewpoint))
    last = runs[-1]
    grasps = last["grasps"]
    timing = {k: float(np.median([r["times"][k] for r in runs])) for k in STAGES + ("total",)}
    doc = {
        "points": int(len(points)),
        "samples": int(len(last["input"].sample_index)),
        "candidates": int(len(grasps)),
        "timing_s": timing,
        "cpu_s": {k: float(np.median([r["times"]["cpu"][k] for r in runs])) for k in STAGES + ("total",)},
        "timing_runs_s": [{k: round(v, 4) for k, v in r["times"].items() if k != "cpu"} for r in runs],
        "counts": {"points_read": int(len(points)), "points_voxel": int(len(last["cloud"])),
                   "points_above_table": int(len(last["input"].points)),
                   "table_plane": None if last["input"].scene.table_plane is None else last["input"].scene.table_plane.tolist(),
                   "hypotheses": int(len(last["input"].sample_index) * cfg.candidates.num_orientations)},
        "scorer": scorer_name,
        "threads": threads,
        "repeats": args.repeats,
        "cloud": str(args.cloud),
        "viewpoint": viewpoint.tolist(),
        "load_average": list(os.getloadavg()),
    }
    if args.gt:
        doc.update(judge_on_truth(grasps, args.gt, gripper, cfg, threads))
    doc["peak_memory_mib"] = _peak_mib()
    # What the libraries (Open3D, torch when the CNN scores) and the input take before any work.
    doc["peak_memory_before_work_mib"] = peak_before
    ref = GPD_REFERENCE
    doc["gpd_reference"] = ref
    doc["speedup_vs_gpd"] = {k: (ref[k] / timing[k] if timing[k] > 0 else None) for k in STAGES + ("total",)}
    doc["config"] = config_dict(cfg)
    write_json(args.json, doc)
    grasps.save_npz(sidecar_path(args.json, ".grasps.npz"))
    print(f"bench grasp-stage: {doc['candidates']} candidates from {doc['samples']} samples, "
          f"total {timing['total']:.3f} s (median of {args.repeats}), peak {doc['peak_memory_mib']:.0f} MiB"
          + (f", antipodal fraction {doc['antipodal_fraction']:.3f}, top-50 {doc['top50_antipodal_precision']:.3f}"
             if args.gt else ""))
    return 0
