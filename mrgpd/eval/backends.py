"""Where the clutter-removal rounds run: `ray`, over a Ray cluster (the `local` process pool
lives in mrgpd.eval.trials).

    for round_index, attempts in ray_round_results(cfg, spec, jobs, workers=4, address="auto"):
        ...

`jobs` are (round_index, seed) pairs made by `trials.round_seed(seed, index)`, exactly as the
local backend makes them, and each round runs through the same `trials.run_round`, so the
attempts records are the same on both backends (their planning times aside, which are
measured). Ray workers are actors: each builds its planner (network weights, object set,
config) once and then takes rounds from the driver, one at a time, as it finishes the last;
the config and spec go through the object store once. Each round makes its PyBullet world
from the round's seed, as the local backend does, since reusing one world would change the
scenes. Every Ray node needs mrgpd installed (`pip install -e '.[ray]'`), as the actors
import it and read its weights and meshes there.
"""
from __future__ import annotations

import copy
from typing import Iterator

from ..config import Config
from ..errors import InputError


class RoundWorker:
    """One Ray actor's state: the planner, built once, and the round loop."""

    def __init__(self, cfg: Config, spec, threads: int) -> None:
        from .trials import _pipeline_planner

        self.cfg = copy.deepcopy(cfg)
        self.cfg.runtime.threads = max(1, int(threads))  # this actor's share; the pipeline applies it
        self.spec = spec
        self.planner = _pipeline_planner(self.cfg, spec.target)

    def run(self, round_index: int, seed: int) -> tuple[int, list[dict]]:
        from .trials import run_round

        return round_index, run_round(self.cfg, self.spec, seed, self.planner, round_index)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise InputError("--backend ray: Ray is not installed (pip install -e '.[ray]')") from None
    return ray


def ray_round_results(cfg: Config, spec, jobs: list[tuple[int, int]], workers: int,
                      address: str | None = None) -> Iterator[tuple[int, list[dict]]]:
    """(round_index, attempts) of every job, in the order the rounds finish, from `workers`
    Ray actors. address None starts a private local Ray with `workers` x threads CPUs (and
    stops it at the end); "auto" or "HOST:PORT" joins a running cluster (`ray start --head`)."""
    ray = _import_ray()
    if workers < 1:
        raise InputError(f"--workers {workers}: must be at least 1")
    threads = max(1, cfg.runtime.threads // workers)
    started = False
    if not ray.is_initialized():
        try:
            if address:
                ray.init(address=address, logging_level="warning", log_to_driver=True)
            else:
                ray.init(num_cpus=workers * threads, include_dashboard=False, logging_level="warning")
        except ConnectionError as e:
            raise InputError(f"--address {address}: no Ray cluster there ({e})") from None
        started = True
    try:
        cfg_ref, spec_ref = ray.put(cfg), ray.put(spec)
        actor = ray.remote(num_cpus=threads)(RoundWorker)
        pool = [actor.remote(cfg_ref, spec_ref, threads) for _ in range(min(workers, len(jobs)))]
        pending = list(jobs)
        running = {}
        for a in pool:  # one round in flight per actor: the next goes to whichever finishes first
            if pending:
                index, seed = pending.pop(0)
                running[a.run.remote(index, seed)] = a
        while running:
            done, _ = ray.wait(list(running), num_returns=1)
            a = running.pop(done[0])
            if pending:
                index, seed = pending.pop(0)
                running[a.run.remote(index, seed)] = a
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()
