"""The VGN/GIGA clutter-removal experiment.

A round: a fresh scene of K objects, then repeatedly: render the single (noisy)
view, ask the planner, execute its best grasp, remove the object on success.
The round stops when the table is clear, the planner finds nothing, or after
`max_consecutive_failures` failures in a row (and, protocol "mrgpd" only, after
3 x objects attempts). Success rate = successes / attempts; declutter rate = successes /
objects placed, GIGA's (experiments/clutter_removal.py: success / total_objs): an object
knocked out of the workspace is not cleared, it is counted apart (`objects_knocked_out`).

As VGN's `run(grasp_plan_fn)`, the loop takes a plan function `plan(frame) -> Plan`
and knows nothing of how it plans; `run_trials` takes a factory
`make_plan(cfg, target) -> plan` that each worker process calls once (the CLI passes
one that builds the GraspPipeline), so MR-GPD, GPD without screening, the oracle
segmenter and future planners all run through the same loop.
"""
from __future__ import annotations

import ctypes
import json
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..config import Config, with_values
from ..errors import InputError
from ..geometry import matrix_to_quat_xyzw
from ..io import atomic_write_bytes, read_bytes_limited
from ..sim.world import World
from ..types import GraspSet, RGBDFrame
from ..vis3d import write_vis3d
from .report import MAX_ATTEMPTS_BYTES, wilson_interval


@dataclass
class Plan:
    """What a planner answers for one view.

    grasps: world frame, best first (the loop executes the first).  depth_tolerant: (N,) bool per
    grasp, or None (recorded as False).  labels: the planner's class name per instance id it
    uses.  timing_s: seconds per planning stage (recorded as they are).  result: the planner's
    whole result where it has one (a mrgpd.pipeline.PipelineResult), for `--vis3d-dir`; else None.
    guarded_overshoot: (N,) m per grasp, how far past it an approach that halts at first contact
    may aim (the pipeline's grasps_guarded_overshoot), or None (0).
    """

    grasps: GraspSet
    depth_tolerant: np.ndarray | None = None
    labels: dict[int, str] = field(default_factory=dict)
    timing_s: dict = field(default_factory=dict)
    result: object = None
    guarded_overshoot: np.ndarray | None = None


PlanFn = Callable[[RGBDFrame], Plan]

#: Attempt-record fields that are measured wall-clock times, so never equal between two runs of
#: the same seed; everything else in a record is (workers, backends and resumed runs alike).
WALL_CLOCK_KEYS = ("planning_time_s", "stage_times_s", "attempt_time_s")


def without_wall_clock(record: dict) -> dict:
    """An attempt record without its WALL_CLOCK_KEYS: what two runs of one seed must agree on."""
    return {k: v for k, v in record.items() if k not in WALL_CLOCK_KEYS}
PlannerFactory = Callable[[Config, object], PlanFn]  # (config, target) -> plan function


@dataclass
class TrialSpec:
    scene_type: str
    num_objects: int
    split: str
    max_consecutive_failures: int = 2
    target: object = None   # a class name or an ordered list of class names, or None
    vis3d_dir: str | None = None  # write each attempt's 3D view (mrgpd.vis3d) here as round<R>_attempt<K>.html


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
        unfit = set(world.unfit_objects())  # wider than the hand's opening on every side
        failures = 0
        k = 0
        # GIGA's rounds (experiments/clutter_removal.py, run) end on an empty table, no grasp, or
        # MAX_CONSECUTIVE_FAILURES = 2 failures in a row, with no cap on the attempts.
        cap = np.inf if cfg.sim.protocol == "giga" else 3 * num_placed
        while world.objects() and failures < spec.max_consecutive_failures and k < cap:
            t_attempt = time.perf_counter()
            frame = world.render()
            t = time.perf_counter()
            result = plan(frame)
            planning_time = time.perf_counter() - t
            grasps = result.grasps
            if spec.vis3d_dir and result.result is not None:
                write_vis3d(f"{spec.vis3d_dir}/round{round_index:03d}_attempt{k}.html", result.result, grasps,
                            world.gripper, frame, cfg, title=f"mrgpd: round {round_index}, attempt {k}")
            rec = {"round": round_index, "seed": seed, "attempt": k, "objects_placed": num_placed,
                   "objects_left": len(world.objects()), "planning_time_s": planning_time,
                   "stage_times_s": {k_: round(float(v), 4) for k_, v in result.timing_s.items()},
                   "depth_noise_scale": world.last_depth_scale,
                   "depth_scale": None if result.result is None else result.result.depth_scale.to_json()}
            if len(grasps) == 0:
                rec.update(success=False, reason="no_grasp", instance_id=0, label="", score=None, width=None,
                           labels_left=sorted(o.label for o in world.objects()),
                           attempt_time_s=time.perf_counter() - t_attempt)
                attempts.append(rec)
                break
            T_world_grasp, width = grasps.poses[0], float(grasps.widths[0])
            knocked_before = world.knocked_out
            # The object at the closing region, before the move: what a grasp that held nothing went for.
            aimed_at = world.object_at(T_world_grasp[:3, 3])
            aim_past = 0.0 if result.guarded_overshoot is None else float(result.guarded_overshoot[0])
            outcome = world.execute_grasp(T_world_grasp, width, aim_past)
            # The planner's instance ids are its own (a segmenter's numbering); `label` is
            # the simulator's name of the object actually lifted, when one was, `target_label`
            # that of the object lifted or else gone for, and `planned_label` the class the
            # planner took its target for.
            held, target_id = int(outcome.instance_id), int(grasps.instance_ids[0])
            went_for = held or aimed_at
            planned = result.labels
            rec.update(success=bool(outcome.success), reason=outcome.reason,
                       instance_id=target_id, label=labels.get(held, ""),
                       target_label=labels.get(went_for, ""),
                       planned_label=planned.get(target_id, ""),
                       held_instance_id=held,
                       score=float(grasps.scores[0]), width=width,
                       position=T_world_grasp[:3, 3].tolist(),
                       quaternion_xyzw=matrix_to_quat_xyzw(T_world_grasp[:3, :3]).tolist(),
                       touched=[labels.get(i, "table" if i == 0 else "") for i in outcome.touched],
                       approach_short_m=outcome.to_dict()["approach_short_m"],
                       depth_tolerant=bool(result.depth_tolerant is not None and result.depth_tolerant[0]),
                       aim_past_m=aim_past if world.cfg.sim.use_guarded_overshoot else 0.0,
                       camera_position=np.asarray(frame.T_world_camera)[:3, 3].tolist(),
                       knocked_out=world.knocked_out - knocked_before,
                       target_fits_hand=went_for not in unfit,
                       attempt_time_s=time.perf_counter() - t_attempt)  # render, plan and execute
            attempts.append(rec)
            failures = 0 if outcome.success else failures + 1
            k += 1
        cleared = num_placed - len(world.objects())
        for r in attempts:
            r["objects_cleared_in_round"] = cleared  # removed by any means (grasped or knocked out)
            r["objects_knocked_out_in_round"] = world.knocked_out
            r["objects_unfit_in_round"] = len(unfit)
    finally:
        world.close()
    return attempts


def summarize(attempts: list[dict], rounds: int, cfg: Config) -> dict:
    """The sim-trials JSON (docs/FORMATS.md)."""
    by_round: dict[tuple, dict] = {}
    for r in attempts:
        by_round[_round_key(r)] = r
    real = [r for r in attempts if r["reason"] != "no_grasp"]
    successes = sum(1 for r in real if r["success"])
    objects_total = sum(r["objects_placed"] for r in by_round.values())
    objects_cleared = sum(r["objects_cleared_in_round"] for r in by_round.values())
    knocked_out = sum(r.get("objects_knocked_out_in_round", 0) for r in by_round.values())
    times = np.array([r["planning_time_s"] for r in attempts], dtype=np.float64)
    # Older attempt files have no attempt_time_s: their throughput is unknown (None).
    spent = [r["attempt_time_s"] for r in attempts if "attempt_time_s" in r]
    stages = sorted({k for r in attempts for k in r["stage_times_s"]})
    reasons: dict[str, int] = {}
    for r in attempts:
        reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    # Objects no grasp of this hand can hold, and the attempts that went for them: reported
    # apart, so that the planner is not charged with them (older files: all fit).
    fitting = [r for r in real if r.get("target_fits_hand", True)]
    fitting_successes = sum(1 for r in fitting if r["success"])
    return {
        "rounds": rounds,
        "attempts": len(real),
        "successes": successes,
        "objects_total": objects_total,
        "objects_cleared": objects_cleared,
        "objects_knocked_out": knocked_out,
        "objects_unfit": sum(r.get("objects_unfit_in_round", 0) for r in by_round.values()),
        "attempts_on_unfit_objects": len(real) - len(fitting),
        "success_rate_fitting_targets": fitting_successes / len(fitting) if fitting else 0.0,
        "success_rate": successes / len(real) if real else 0.0,
        "success_rate_ci95": wilson_interval(successes, len(real)),
        "declutter_rate": declutter_rate(attempts),
        "planning_time_s": {"median": float(np.median(times)) if len(times) else None,
                            "p95": float(np.percentile(times, 95)) if len(times) else None},
        "stage_time_s_median": {k: float(np.median([r["stage_times_s"].get(k, 0.0) for r in attempts]))
                                for k in stages},
        # Throughput of one worker process (runtime.threads threads): executed attempts and the
        # views that found nothing, over the wall time spent on them (scene set-up not counted).
        "attempts_per_minute_per_worker": (60.0 * len(spent) / sum(spent)
                                           if spent and len(spent) == len(attempts) and sum(spent) > 0 else None),
        "outcomes": reasons,
        "config": cfg.to_dict(),
    }


def _round_key(r: dict) -> tuple:
    """A round's identity among attempts of several base seeds (sim-trials --seeds)."""
    return r.get("base_seed"), r["round"]


def _sort_key(key: tuple) -> tuple:
    """A `_round_key` made sortable when some records (older files) carry no base seed."""
    return (-1 if key[0] is None else key[0], key[1])


def declutter_rate(attempts: list[dict]) -> float:
    """GIGA's declutter rate (experiments/clutter_removal.py: success / total_objs): successful
    grasps over the objects placed, summed over the rounds in `attempts` (one dict per attempt,
    as run_round writes them; a round's objects counted once, from any of its records)."""
    placed = {_round_key(r): r["objects_placed"] for r in attempts}
    successes = sum(1 for r in attempts if r["reason"] != "no_grasp" and r["success"])
    total = sum(placed.values())
    return successes / total if total else 0.0


def across_seeds(summaries: list[dict]) -> dict:
    """Mean and sample standard deviation (ddof 1; 0 for one seed) of the success and declutter
    rates over per-seed `summarize` results, and each seed's rates with its interval."""
    out: dict = {"seeds": len(summaries)}
    for key in ("success_rate", "declutter_rate"):
        v = np.array([s[key] for s in summaries], dtype=np.float64)
        out[key] = {"mean": float(v.mean()) if len(v) else None,
                    "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0}
    return out


# ---- the attempts file: appended as rounds finish, so a killed run keeps them -----------------


class AttemptsLog:
    """The attempts JSONL of a run, kept on disk as it grows.

    Rounds are keyed by `_round_key` (base seed, round index): a run of several base seeds
    (--seeds) holds each seed's rounds. Each finished round's lines are appended in one write,
    flushed and fsync'ed, so a run killed
    (Ctrl-C, SIGKILL, power) loses at most the rounds in flight. A round is written whole because
    its lines carry its end (`objects_cleared_in_round`). `resume=True` keeps the rounds already
    there (a torn last write, and the round it belongs to, are dropped); otherwise the file starts
    empty. `finish()` rewrites it sorted by round (atomically), so a resumed run's file equals an
    uninterrupted one's, and returns the attempts for the summary.
    """

    def __init__(self, path, resume: bool) -> None:
        self.path = Path(path)
        self.rounds: dict[tuple, list[dict]] = {}
        if resume and self.path.exists():
            self.rounds = self._read_complete_rounds()
        self._rewrite()  # the file now holds exactly the kept rounds (or nothing)
        # O_NOFOLLOW: the file _rewrite just made, never a link put in its place since.
        self.file = os.fdopen(os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_NOFOLLOW | os.O_CLOEXEC), "ab")

    def _read_complete_rounds(self) -> dict[tuple, list[dict]]:
        # Bounded, a regular file only: a FIFO or a link to /dev/zero is refused, not read forever.
        data = read_bytes_limited(self.path, MAX_ATTEMPTS_BYTES, "attempts file")
        end = data.rfind(b"\n") + 1
        torn = end < len(data)
        rounds: dict[tuple, list[dict]] = {}
        order: list[tuple] = []
        for n, line in enumerate(data[:end].splitlines(), 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                r = (rec.get("base_seed"), int(rec["round"]))
            except (ValueError, KeyError, TypeError):
                raise InputError(f"{self.path}: line {n} is not an attempt record; cannot resume from it") from None
            rounds.setdefault(r, []).append(rec)
            order.append(r)
        if torn and order:
            # The torn write was one round's lines: those of it before the tear went with it.
            rounds.pop(order[-1], None)
        return rounds

    def _rewrite(self) -> None:
        atomic_write_bytes(self.path, b"".join(json.dumps(r).encode() + b"\n"
                                                for i in sorted(self.rounds, key=_sort_key) for r in self.rounds[i]))

    def append_round(self, round_index: int, attempts: list[dict]) -> None:
        self.file.write(b"".join(json.dumps(r).encode() + b"\n" for r in attempts))
        self.file.flush()
        os.fsync(self.file.fileno())
        base = attempts[0].get("base_seed") if attempts else None
        self.rounds[(base, round_index)] = attempts

    def close(self) -> None:
        if not self.file.closed:
            self.file.close()

    def finish(self) -> list[dict]:
        self.close()
        self._rewrite()
        return [r for i in sorted(self.rounds, key=_sort_key) for r in self.rounds[i]]


# ---- parallel rounds: each worker builds its planner once ------------------------------
_WORKER: dict = {}


def _die_with_parent() -> None:
    """A worker process ends when the process that started it does, even on SIGKILL (which runs no
    clean-up): Linux's PR_SET_PDEATHSIG, and a watchdog thread for other systems."""
    parent = os.getppid()
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(1.0)

    threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != parent:  # the parent died before the death signal was armed
        os._exit(1)


def _init_worker(cfg: Config, spec: TrialSpec, threads: int, make_plan: PlannerFactory,
                 child: bool = False) -> None:
    if child:
        _die_with_parent()
        # Ctrl-C reaches the whole process group: the driver stops the pool, workers stay quiet.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    # This worker's share of the threads; the planner applies it.
    cfg = with_values(cfg, {"runtime.threads": max(1, int(threads))}, "trial worker")
    _WORKER["cfg"], _WORKER["spec"] = cfg, spec
    _WORKER["plan"] = make_plan(cfg, spec.target)


def _worker_round(args: tuple[int, int]) -> tuple[int, list[dict]]:
    round_index, seed = args
    return round_index, run_round(_WORKER["cfg"], _WORKER["spec"], seed, _WORKER["plan"], round_index)


def run_trials(cfg: Config, spec: TrialSpec, rounds: int, seed: int, make_plan: PlannerFactory, workers: int = 1,
               progress=None, skip_rounds=(), on_round=None, backend: str = "local", address: str | None = None) -> list[dict]:
    """All rounds (except `skip_rounds`, e.g. those a resumed run already has), each with the plan
    function `make_plan(cfg, spec.target)` built once per worker (a module-level function, so that
    spawned workers and Ray actors can import it), in parallel over `workers` processes (backend "local") or Ray actors (backend "ray", on the cluster at
    `address`; mrgpd.eval.backends); returns their attempts in round order.

    on_round(round_index, attempts) is called in the driver as each round finishes (in the order
    they finish), so a caller can keep every finished round even if the run is killed later.
    Worker processes end with the driver (Ctrl-C, SIGTERM or SIGKILL)."""
    skip = set(skip_rounds)
    jobs = [(i, round_seed(seed, i)) for i in range(rounds) if i not in skip]
    results: dict[int, list[dict]] = {}

    def done(i: int, res: list[dict]) -> None:
        results[i] = res
        if on_round:
            on_round(i, res)
        if progress:
            progress(res)

    if backend == "ray":
        from .backends import ray_round_results  # lazy: Ray is optional, and backends imports this module

        for i, res in ray_round_results(cfg, spec, jobs, workers, address, make_plan):
            done(i, res)
    elif workers <= 1 or len(jobs) <= 1:
        if jobs:
            _init_worker(cfg, spec, cfg.runtime.threads, make_plan)
        for job in jobs:
            done(*_worker_round(job))
    else:
        threads = max(1, cfg.runtime.threads // workers)
        pool = mp.get_context("spawn").Pool(min(workers, len(jobs)), initializer=_init_worker,
                                            initargs=(cfg, spec, threads, make_plan, True))
        try:
            for i, res in pool.imap_unordered(_worker_round, jobs):
                done(i, res)
            pool.close()
            pool.join()
        finally:
            pool.terminate()  # on an exception or Ctrl-C: no worker outlives the run
    return [r for i in sorted(results) for r in results[i]]
