"""Offline evaluation over recorded RGB-D scenes.

Segmentation: COCO mask AP/AP50, precision and recall at IoU 0.5 (see
mrgpd.segmentation.metrics). Grasps, judged on the ground-truth meshes at their
true poses (never on the partial view):
- top1_success: share of scenes whose best grasp (highest score over all targets)
  is antipodal (friction cone cfg.candidates.friction_deg) and collision-free;
- collision_free: share of chosen grasps (best per target) that are collision-free;
- ap: GraspNet-style AP: for friction coefficients mu in 0.2, 0.4, ..., 1.2, the
  precision of the top-k scored candidates for k = 1..50 (missing grasps count as
  failures), averaged over k, mu and scenes; ap_by_friction: that AP of each mu alone
  (averaged over k and scenes).
"""
from __future__ import annotations

import time

import numpy as np

from .. import io
from ..config import Config
from ..errors import InputError
from ..segmentation.metrics import evaluate_segmentation
from ..types import GraspSet, InstanceMasks
from .ground_truth import GraspJudge, scene_ground_truth

FRICTION_COEFFICIENTS = (0.2, 0.4, 0.6, 0.8, 1.0, 1.2)
AP_TOP_K = 50


def precision_by_friction(judge: GraspJudge, ranked: GraspSet) -> np.ndarray:
    """(len(FRICTION_COEFFICIENTS),) the precision over k = 1..AP_TOP_K of candidates sorted best
    first, averaged over k, for each friction coefficient, judged by `judge` on the true geometry."""
    top = ranked[:AP_TOP_K]
    free = judge.collision_free(top)
    k = np.arange(1, AP_TOP_K + 1)
    aps = []
    for mu in FRICTION_COEFFICIENTS:
        ok = np.zeros(AP_TOP_K)
        if len(top):
            ok[:len(top)] = judge.antipodal(top, float(np.degrees(np.arctan(mu)))) & free
        aps.append(float(np.mean(np.cumsum(ok) / k)))
    return np.array(aps)


def average_precision(judge: GraspJudge, ranked: GraspSet) -> float:
    """GraspNet-style AP: precision_by_friction averaged over the friction coefficients."""
    return float(np.mean(precision_by_friction(judge, ranked)))


def timing_summary(timings: dict[str, list[float]]) -> dict:
    """{stage: {"median", "p95"}} in seconds, from each stage's list of per-frame times."""
    return {k: {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))} for k, v in timings.items()}


def evaluate_scenes(scene_paths, cfg: Config, pipeline, vis_dir=None, progress=None,
                    grasps: bool = True) -> dict:
    """The evaluate JSON (docs/FORMATS.md) over recorded scene folders.

    grasps=False evaluates the segmentation alone (no grasp stage, no ground-truth meshes)."""
    preds: list[InstanceMasks] = []
    gts: list[InstanceMasks] = []
    top1, aps, aps_mu, chosen_free, cand_free = [], [], [], [], []
    timings: dict[str, list[float]] = {}
    per_scene = []
    class_names: set[str] = set()
    for path in scene_paths:
        frame = io.read_scene(path)
        if not grasps:
            if frame.instances is None:
                raise InputError(f"{path}: no instances.png, so no segmentation ground truth to evaluate against")
            t = time.perf_counter()
            masks = pipeline.segmenter.segment(frame)
            timings.setdefault("segmentation", []).append(time.perf_counter() - t)
            labels = {o.instance_id: o.label for o in frame.objects}
            gts.append(InstanceMasks.from_id_image(frame.instances, labels))
            preds.append(masks)
            class_names.update(labels.values())
            per_scene.append({"scene": str(path), "objects": len(frame.objects), "found": len(masks)})
            if progress:
                progress()
            continue
        result = pipeline.run(frame)
        for k, v in result.timing_s.items():
            timings.setdefault(k, []).append(v)
        rec = {"scene": str(path), "objects": len(frame.objects), "found": len(result.objects),
               "grasps": len(result.grasps)}
        if frame.instances is not None:
            labels = {o.instance_id: o.label for o in frame.objects}
            gts.append(InstanceMasks.from_id_image(frame.instances, labels))
            masks = result.segmenter_masks()  # the network's masks: the metrics are of the segmenter
            preds.append(masks if masks is not None else InstanceMasks.empty(*frame.depth_m.shape))
            class_names.update(labels.values())
        if frame.objects:
            truth = scene_ground_truth(frame.objects, np.random.default_rng(0))
            judge = GraspJudge.of_scene(truth, pipeline.gripper, cfg)
            best_ok = judge.success(result.grasps[:1])
            top1.append(bool(best_ok[0]) if len(best_ok) else False)
            aps_mu.append(precision_by_friction(judge, result.candidates))
            aps.append(float(np.mean(aps_mu[-1])))
            if len(result.grasps):
                chosen_free.extend(judge.collision_free(result.grasps).tolist())
            if len(result.candidates):
                cand_free.append(float(judge.collision_free(result.candidates).mean()))
            rec.update(top1_success=top1[-1], ap=aps[-1])
        per_scene.append(rec)
        if vis_dir is not None:
            from .. import vis  # here: only --vis draws
            img = vis.draw_scene(frame, result.masks, result.grasps, pipeline.gripper, result.labels())
            vis.save_rgb(f"{vis_dir}/{frame.name or len(per_scene)}.png", img)
            from ..vis3d import write_vis3d  # and the same scene in 3D
            write_vis3d(f"{vis_dir}/{frame.name or len(per_scene)}.html", result, result.grasps, pipeline.gripper,
                        frame, cfg, title=f"mrgpd: {frame.name}")
        if progress:
            progress()
    seg = evaluate_segmentation(preds, gts, sorted(class_names)) if gts else {}
    return {
        "scenes": len(per_scene),
        "segmentation": seg,
        "grasps": {
            "top1_success": float(np.mean(top1)) if top1 else None,
            "ap": float(np.mean(aps)) if aps else None,
            "ap_by_friction": ({f"{mu:.1f}": float(v) for mu, v in zip(FRICTION_COEFFICIENTS, np.mean(aps_mu, axis=0))}
                               if aps_mu else None),
            "collision_free": float(np.mean(chosen_free)) if chosen_free else None,
            "collision_free_candidates": float(np.mean(cand_free)) if cand_free else None,
        },
        "timing_s": timing_summary(timings),
        "per_scene": per_scene,
    }
