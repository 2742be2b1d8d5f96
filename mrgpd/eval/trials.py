"""The VGN/GIGA clutter-removal experiment.

A round: a fresh scene of K objects, then repeatedly: render the single (noisy)
view, ask the planner, execute its best grasp, remove the object on success.
The round stops when the table is clear, the planner finds nothing, or after
`max_consecutive_failures` failures in a row. Success rate = successes / attempts,
declutter rate = objects removed / objects placed.

As VGN's `run(grasp_plan_fn)`, the loop takes a plan function `plan(frame) -> Plan`
and knows nothing of how it plans; `run_trials` takes a factory
`make_plan(cfg, target) -> plan` that each worker process calls once (the CLI passes
one that builds the GraspPipeline), so MR-GPD, GPD without screening, the oracle
segmenter and future planners all run through the same loop.
"""
from __future__ import annotations

import copy
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..config import Config
from ..geometry import matrix_to_quat_xyzw
from ..sim.world import World
from ..types import GraspSet, RGBDFrame


@dataclass
class Plan:
    """What a planner answers for one view.

    grasps: world frame, best first (the loop executes the first).  depth_tolerant: (N,) bool per
    grasp, or None (recorded as False).  labels: the planner's class name per instance id it
    uses.  timing_s: seconds per planning stage (recorded as they are).
    """

    grasps: GraspSet
    depth_tolerant: np.ndarray | None = None
    labels: dict[int, str] = field(default_factory=dict)
    timing_s: dict = field(default_factory=dict)


PlanFn = Callable[[RGBDFrame], Plan]
PlannerFactory = Callable[[Config, object], PlanFn]  # (config, target) -> plan function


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


def run_round(cfg: Config, spec: TrialSpec, seed: int, plan: PlanFn, round_index: int = 0) -> list[dict]:
    """One clutter-removal round with plan function `plan`; returns one dict per attempt (the
    attempts JSONL lines, docs/FORMATS.md). A view where the planner finds nothing ends the
    round with a `no_grasp` record."""
    world = World(cfg, seed=seed)
    attempts: list[dict] = []
    try:
        objects = world.reset_scene(spec.scene_type, spec.num_objects, spec.split)
        labels = {o.instance_id: o.label for o in objects}
        num_placed = len(objects)
        failures = 0
        k = 0
        while world.objects() and failures < spec.max_consecutive_failures and k < 3 * num_placed:
            frame = world.render()
            t = time.perf_counter()
            result = plan(frame)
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
            outcome = world.execute_grasp(T_world_grasp, width)
            # The planner's instance ids are its own (a segmenter's numbering); `label` is
            # the simulator's name of the object actually lifted, when one was, and
            # `planned_label` the class the planner took its target for.
            held, target_id = int(outcome.instance_id), int(grasps.instance_ids[0])
            planned = result.labels
            rec.update(success=bool(outcome.success), reason=outcome.reason,
                       instance_id=target_id, label=labels.get(held, ""),
                       planned_label=planned.get(target_id, ""),
                       held_instance_id=held,
                       score=float(grasps.scores[0]), width=width,
                       position=T_world_grasp[:3, 3].tolist(),
                       quaternion_xyzw=matrix_to_quat_xyzw(T_world_grasp[:3, :3]).tolist(),
                       touched=[labels.get(i, "table" if i == 0 else "") for i in outcome.touched],
                       approach_short_m=outcome.to_dict()["approach_short_m"],
                       depth_tolerant=bool(result.depth_tolerant is not None and result.depth_tolerant[0]),
                       camera_position=np.asarray(frame.T_world_camera)[:3, 3].tolist())
            attempts.append(rec)
            failures = 0 if outcome.success else failures + 1
            k += 1
        cleared = num_placed - len(world.objects())
        for r in attempts:
            r["objects_cleared_in_round"] = cleared
    finally:
        world.close()
    return attempts


def summarize(attempts: list[dict], rounds: int, cfg: Config) -> dict:
    """The sim-trials JSON (docs/FORMATS.md)."""
    by_round: dict[int, dict] = {}
    for r in attempts:
        by_round[r["round"]] = r
    real = [r for r in attempts if r["reason"] != "no_grasp"]
    successes = sum(1 for r in real if r["success"])
    objects_total = sum(r["objects_placed"] for r in by_round.values())
    objects_cleared = sum(r["objects_cleared_in_round"] for r in by_round.values())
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
        "success_rate": successes / len(real) if real else 0.0,
        "declutter_rate": objects_cleared / objects_total if objects_total else 0.0,
        "planning_time_s": {"median": float(np.median(times)) if len(times) else None,
                            "p95": float(np.percentile(times, 95)) if len(times) else None},
        "stage_time_s_median": {k: float(np.median([r["stage_times_s"].get(k, 0.0) for r in attempts]))
                                for k in stages},
        "outcomes": reasons,
        "config": cfg.to_dict(),
    }


# ---- parallel rounds: each worker builds its planner once ------------------------------
_WORKER: dict = {}


def _init_worker(cfg: Config, spec: TrialSpec, threads: int, make_plan: PlannerFactory) -> None:
    cfg = copy.deepcopy(cfg)
    cfg.runtime.threads = max(1, threads)  # this worker's share; the planner applies it
    _WORKER["cfg"], _WORKER["spec"] = cfg, spec
    _WORKER["plan"] = make_plan(cfg, spec.target)


def _worker_round(args: tuple[int, int]) -> list[dict]:
    round_index, seed = args
    return run_round(_WORKER["cfg"], _WORKER["spec"], seed, _WORKER["plan"], round_index)


def run_trials(cfg: Config, spec: TrialSpec, rounds: int, seed: int, make_plan: PlannerFactory, workers: int = 1,
               progress=None) -> list[dict]:
    """All rounds, in parallel over `workers` processes, each with the plan function
    `make_plan(cfg, spec.target)` built once per worker (a module-level function, so that spawned
    workers can import it); attempts in round order, the same for any `workers`."""
    jobs = [(i, round_seed(seed, i)) for i in range(rounds)]
    results: dict[int, list[dict]] = {}
    if workers <= 1:
        _init_worker(cfg, spec, cfg.runtime.threads, make_plan)
        for job in jobs:
            results[job[0]] = _worker_round(job)
            if progress:
                progress(results[job[0]])
    else:
        threads = max(1, cfg.runtime.threads // workers)
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                 initargs=(cfg, spec, threads, make_plan)) as ex:
            for job, res in zip(jobs, ex.map(_worker_round, jobs)):
                results[job[0]] = res
                if progress:
                    progress(res)
    return [r for i in range(rounds) for r in results[i]]
