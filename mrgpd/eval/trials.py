"""The VGN/GIGA clutter-removal experiment.

A round: a fresh scene of K objects, then repeatedly: render the single (noisy)
view, ask the planner, execute its best grasp, remove the object on success.
The round stops when the table is clear, the planner finds nothing, or after
`max_consecutive_failures` failures in a row (and, protocol "mrgpd" only, after
3 x objects attempts). Success rate = successes / attempts; declutter rate = successes /
objects placed, GIGA's (experiments/clutter_removal.py: success / total_objs): an object
knocked out of the workspace is not cleared, it is counted apart (`objects_knocked_out`).

The loop takes any planner callable `planner(frame) -> PipelineResult` (its
`grasps` in the world frame, best first, and its `timing_s` per stage), so
GPD-without-screening, the oracle segmenter and future planners all run through
the same loop.
"""
from __future__ import annotations

import copy
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..config import Config
from ..geometry import matrix_to_quat_xyzw
from ..types import RGBDFrame

Planner = Callable[[RGBDFrame], "PipelineResult"]  # noqa: F821 (mrgpd.pipeline, imported lazily)


@dataclass
class TrialSpec:
    scene_type: str
    num_objects: int
    split: str
    max_consecutive_failures: int = 2
    target: object = None   # a class name or an ordered list of class names, or None


def round_seed(base_seed: int, round_index: int) -> int:
    """Each round is reproducible from its own seed, whatever the worker that runs it."""
    return int(np.random.SeedSequence([base_seed, round_index]).generate_state(1)[0])


def run_round(cfg: Config, spec: TrialSpec, seed: int, planner: Planner, round_index: int = 0) -> list[dict]:
    """One clutter-removal round; returns one dict per attempt (the attempts JSONL lines).

    A round where the planner finds nothing on the first view still counts its objects
    (as not cleared) through a final record with `"attempt": null`.
    """
    from ..sim.world import World

    world = World(cfg, seed=seed)
    attempts: list[dict] = []
    try:
        objects = world.reset_scene(spec.scene_type, spec.num_objects, spec.split)
        labels = {o.instance_id: o.label for o in objects}
        num_placed = len(objects)
        failures = 0
        k = 0
        # GIGA's rounds (experiments/clutter_removal.py, run) end on an empty table, no grasp, or
        # MAX_CONSECUTIVE_FAILURES = 2 failures in a row, with no cap on the attempts.
        cap = np.inf if cfg.sim.protocol == "giga" else 3 * num_placed
        while world.objects() and failures < spec.max_consecutive_failures and k < cap:
            frame = world.render()
            t = time.perf_counter()
            result = planner(frame)
            planning_time = time.perf_counter() - t
            grasps = result.grasps
            rec = {"round": round_index, "seed": seed, "attempt": k, "objects_placed": num_placed,
                   "objects_left": len(world.objects()), "planning_time_s": planning_time,
                   "stage_times_s": {k_: round(float(v), 4) for k_, v in result.timing_s.items()},
                   "depth_noise_scale": world.last_depth_scale}
            if len(grasps) == 0:
                rec.update(success=False, reason="no_grasp", instance_id=0, label="", score=None, width=None,
                           labels_left=sorted(o.label for o in world.objects()))
                attempts.append(rec)
                break
            T_world_grasp, width = grasps.poses[0], float(grasps.widths[0])
            knocked_before = world.knocked_out
            outcome = world.execute_grasp(T_world_grasp, width)
            # The planner's instance ids are its own (a segmenter's numbering); `label` is
            # the simulator's name of the object actually lifted, when one was, and
            # `planned_label` the class the planner took its target for.
            held, target_id = int(outcome.instance_id), int(grasps.instance_ids[0])
            planned = {o.instance_id: o.label for o in result.objects}
            rec.update(success=bool(outcome.success), reason=outcome.reason,
                       instance_id=target_id, label=labels.get(held, ""),
                       planned_label=planned.get(target_id, ""),
                       held_instance_id=held,
                       score=float(grasps.scores[0]), width=width,
                       position=T_world_grasp[:3, 3].tolist(),
                       quaternion_xyzw=matrix_to_quat_xyzw(T_world_grasp[:3, :3]).tolist(),
                       touched=[labels.get(i, "table" if i == 0 else "") for i in outcome.touched],
                       approach_short_m=outcome.to_dict()["approach_short_m"],
                       depth_tolerant=bool(result.grasps_depth_tolerant[0]),
                       camera_position=np.asarray(frame.T_world_camera)[:3, 3].tolist(),
                       knocked_out=world.knocked_out - knocked_before)
            attempts.append(rec)
            failures = 0 if outcome.success else failures + 1
            k += 1
        cleared = num_placed - len(world.objects())
        for r in attempts:
            r["objects_cleared_in_round"] = cleared  # removed by any means (grasped or knocked out)
            r["objects_knocked_out_in_round"] = world.knocked_out
    finally:
        world.close()
    return attempts


def summarize(attempts: list[dict], rounds: int, cfg: Config) -> dict:
    """The sim-trials JSON of CONTRACTS section 5."""
    by_round: dict[tuple, dict] = {}
    for r in attempts:
        by_round[_round_key(r)] = r
    real = [r for r in attempts if r["reason"] != "no_grasp"]
    successes = sum(1 for r in real if r["success"])
    objects_total = sum(r["objects_placed"] for r in by_round.values())
    objects_cleared = sum(r["objects_cleared_in_round"] for r in by_round.values())
    knocked_out = sum(r.get("objects_knocked_out_in_round", 0) for r in by_round.values())
    times = np.array([r["planning_time_s"] for r in attempts], dtype=np.float64)
    stages = sorted({k for r in attempts for k in r["stage_times_s"]})
    reasons: dict[str, int] = {}
    for r in attempts:
        reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    return {
        "rounds": rounds,
        "attempts": len(real),
        "successes": successes,
        "objects_total": objects_total,
        "objects_cleared": objects_cleared,
        "objects_knocked_out": knocked_out,
        "success_rate": successes / len(real) if real else 0.0,
        "success_rate_ci95": wilson_interval(successes, len(real)),
        "declutter_rate": declutter_rate(attempts),
        "planning_time_s": {"median": float(np.median(times)) if len(times) else None,
                            "p95": float(np.percentile(times, 95)) if len(times) else None},
        "stage_time_s_median": {k: float(np.median([r["stage_times_s"].get(k, 0.0) for r in attempts]))
                                for k in stages},
        "outcomes": reasons,
        "config": cfg.to_dict(),
    }


def _round_key(r: dict) -> tuple:
    """A round's identity among attempts of several base seeds (sim-trials --seeds)."""
    return r.get("base_seed"), r["round"]


def declutter_rate(attempts: list[dict]) -> float:
    """GIGA's declutter rate (experiments/clutter_removal.py: success / total_objs): successful
    grasps over the objects placed, summed over the rounds in `attempts` (one dict per attempt,
    as run_round writes them; a round's objects counted once, from any of its records)."""
    placed = {_round_key(r): r["objects_placed"] for r in attempts}
    successes = sum(1 for r in attempts if r["reason"] != "no_grasp" and r["success"])
    total = sum(placed.values())
    return successes / total if total else 0.0


def wilson_interval(k: int, n: int, z: float = 1.959964) -> list[float] | None:
    """The Wilson score interval [lo, hi] (95 % by default) of a binomial rate k / n; None for n = 0."""
    if n == 0:
        return None
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [float(centre - half), float(centre + half)]


def across_seeds(summaries: list[dict]) -> dict:
    """Mean and sample standard deviation (ddof 1; 0 for one seed) of the success and declutter
    rates over per-seed `summarize` results, and each seed's rates with its interval."""
    out: dict = {"seeds": len(summaries)}
    for key in ("success_rate", "declutter_rate"):
        v = np.array([s[key] for s in summaries], dtype=np.float64)
        out[key] = {"mean": float(v.mean()) if len(v) else None,
                    "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0}
    return out


# ---- parallel rounds: each worker builds its pipeline once ------------------------------
_WORKER: dict = {}


def _pipeline_planner(cfg: Config, target) -> Planner:
    from ..pipeline import GraspPipeline

    pipeline = GraspPipeline(cfg)
    return lambda frame: pipeline.run(frame, target)


def _init_worker(cfg: Config, spec: TrialSpec, threads: int) -> None:
    cfg = copy.deepcopy(cfg)
    cfg.runtime.threads = max(1, threads)  # this worker's share; the pipeline applies it
    _WORKER["cfg"], _WORKER["spec"] = cfg, spec
    _WORKER["planner"] = _pipeline_planner(cfg, spec.target)


def _worker_round(args: tuple[int, int]) -> list[dict]:
    round_index, seed = args
    return run_round(_WORKER["cfg"], _WORKER["spec"], seed, _WORKER["planner"], round_index)


def run_trials(cfg: Config, spec: TrialSpec, rounds: int, seed: int, workers: int = 1, progress=None) -> list[dict]:
    """All rounds, in parallel over `workers` processes; attempts in round order."""
    jobs = [(i, round_seed(seed, i)) for i in range(rounds)]
    results: dict[int, list[dict]] = {}
    if workers <= 1:
        _init_worker(cfg, spec, cfg.runtime.threads)
        for job in jobs:
            results[job[0]] = _worker_round(job)
            if progress:
                progress(results[job[0]])
    else:
        import multiprocessing as mp

        threads = max(1, cfg.runtime.threads // workers)
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                 initargs=(cfg, spec, threads)) as ex:
            for job, res in zip(jobs, ex.map(_worker_round, jobs)):
                results[job[0]] = res
                if progress:
                    progress(res)
    return [r for i in range(rounds) for r in results[i]]
