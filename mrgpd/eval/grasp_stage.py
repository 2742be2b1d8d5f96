"""The grasp-stage benchmark (`mrgpd bench grasp-stage`): the planner's own point-cloud path
(GraspPipeline.run_cloud, as `mrgpd detect CLOUD` runs it) on one cloud, timed stage by stage
the way GPD's numbers are taken, and its candidates judged on complete true surfaces.

GPD's grasp stage is preprocess (voxels, normals, table plane, sampling), candidates,
grasp images and scoring. Ours maps onto it as: preprocess = the pipeline's "cloud"
(voxels, normals) and "segmentation" (table plane and Euclidean clusters) stages; then
"candidates" (table plane, samples, frames, hand search, FCL), "screening" (nearest-object
assignment and the depth-tolerance check), "descriptors" and "scoring".
"""
from __future__ import annotations

import numpy as np

from ..config import Config
from ..geometry import make_transform
from ..gripper import GripperGeometry
from ..pipeline import GraspPipeline, PipelineResult
from ..types import GraspSet
from .ground_truth import GraspJudge

STAGES = ("preprocess", "candidates", "screening", "descriptors", "scoring")
_PIPELINE_STAGES = {"preprocess": ("cloud", "segmentation"), "candidates": ("candidates",),
                    "screening": ("screening",), "descriptors": ("descriptors",), "scoring": ("scoring",)}
TOP_K = 50


def run_grasp_stage(pipeline: GraspPipeline, points: np.ndarray, viewpoint: np.ndarray | None = None
                    ) -> tuple[PipelineResult, GraspSet, dict, dict]:
    """One timed pass on `points` (N,3) seen from `viewpoint` (3,) in the same frame (default the
    origin). Returns (the pipeline result, its candidates in the cloud's frame, wall seconds and
    CPU seconds per STAGES + "total")."""
    viewpoint = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64).reshape(3)
    # run_cloud takes the camera at the origin: shift the cloud, and its "world" back by the same.
    result = pipeline.run_cloud(np.asarray(points, dtype=np.float64) - viewpoint,
                                T_world_camera=make_transform(np.eye(3), viewpoint))
    c = result.candidates
    candidates = GraspSet(c.poses, c.widths, c.scores, c.instance_ids, "camera")
    wall, cpu = ({k: float(sum(t.get(s, 0.0) for s in _PIPELINE_STAGES[k])) for k in STAGES}
                 for t in (result.timing_s, result.cpu_s))
    wall["total"], cpu["total"] = float(result.timing_s["total"]), float(result.cpu_s["total"])
    return result, candidates, wall, cpu


def judge_on_truth(grasps: GraspSet, points: np.ndarray, normals: np.ndarray, gripper: GripperGeometry,
                   cfg: Config, threads: int = 1) -> dict:
    """Antipodal and collision-free on complete true surfaces `points`, `normals` (N,3), same frame
    as `grasps`, the table among the points (GraspJudge with no table plane): the fraction of
    all candidates, and among the TOP_K best-scored."""
    if len(grasps) == 0:
        return {"antipodal_fraction": 0.0, "top50_antipodal_precision": 0.0, "gt_points": len(points)}
    judge = GraspJudge(points, normals, gripper, cfg, None, workers=threads)
    antipodal, free = judge.antipodal(grasps), judge.collision_free(grasps)
    good = antipodal & free
    top = np.argsort(-grasps.scores, kind="stable")[:TOP_K]
    return {"antipodal_fraction": float(good.mean()), "top50_antipodal_precision": float(good[top].mean()),
            "gt_points": int(len(points)), "gt_antipodal_only_fraction": float(antipodal.mean()),
            "gt_collision_free_fraction": float(free.mean()), "gt_good": int(good.sum()),
            "top50_count": int(len(top))}
