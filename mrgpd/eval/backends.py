"""Work on a Ray cluster: sim-trials rounds and gen-grasp-data scenes with `--backend ray`
(the `local` process pools live in mrgpd.eval.trials and commands/gen_grasp_data.py).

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
import it and read its weights and meshes there. gen-grasp-data's scenes go to one-CPU actors
that apply its per-scene function (`ray_map_unordered`), unordered as its process pool is;
`record`'s scenes are rendered by actors that each hold one World and written by the driver.
"""
from __future__ import annotations

import contextlib
import socket
from typing import Iterator

from ..config import Config, with_values
from ..errors import InputError
from ..sim.randomize import SceneRandomizer
from ..sim.record import render_scene
from ..sim.world import World
from .trials import run_round


class RoundWorker:
    """One Ray actor's state: the planner, built once, and the round loop."""

    def __init__(self, cfg: Config, spec, threads: int, make_plan) -> None:
        # This actor's share of the threads; the pipeline applies it.
        self.cfg = with_values(cfg, {"runtime.threads": max(1, int(threads))}, "round worker")
        self.spec = spec
        self.planner = make_plan(self.cfg, spec.target)

    def run(self, round_index: int, seed: int) -> tuple[int, list[dict]]:
        return round_index, run_round(self.cfg, self.spec, seed, self.planner, round_index)


class RecordWorker:
    """One Ray actor's World (made once), rendering `record`'s scenes by index."""

    def __init__(self, cfg: Config, seed: int, scene_type: str, num_objects: int, split: str) -> None:
        self.world = World(cfg, 0)
        self.randomizer = None
        if cfg.render.randomize:
            self.randomizer = SceneRandomizer(cfg)
        self.args = (seed, scene_type, num_objects, split)

    def run(self, index: int):
        seed, scene_type, num_objects, split = self.args
        return index, render_scene(self.world, seed, index, scene_type, num_objects, split, self.randomizer)


class CallWorker:
    """A Ray actor that applies one picklable module-level function to each job it is given."""

    def __init__(self, fn) -> None:
        self.fn = fn

    def run(self, job):
        return self.fn(job)


def _import_ray():
    try:  # lazy: Ray is optional (the ray extra)
        import ray
    except ImportError:
        raise InputError("--backend ray: Ray is not installed (pip install -e '.[ray]')") from None
    return ray


def _check_reachable(address: str) -> None:
    """A HOST:PORT (or ray://HOST:PORT) that nothing answers on fails here, in seconds, with one line;
    Ray itself keeps retrying for minutes."""
    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise InputError(f"--address {address}: expected auto, HOST:PORT or ray://HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as e:
        raise InputError(f"--address {address}: no Ray head answers there ({e})") from None


@contextlib.contextmanager
def ray_session(address: str | None, num_cpus: int):
    """Ray, joined at `address` ("auto" or "HOST:PORT": a cluster from `ray start --head`), or
    with address None a private local Ray of `num_cpus` CPUs, stopped on leaving. A Ray the
    caller already initialised is used as it is and left running."""
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        try:
            if address:
                if address != "auto":
                    _check_reachable(address)
                ray.init(address=address, logging_level="warning")
            else:
                ray.init(num_cpus=num_cpus, include_dashboard=False, logging_level="warning")
        except ConnectionError as e:
            raise InputError(f"--address {address}: no Ray cluster there ({e})") from None
        started = True
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def _drain(ray, actors: list, jobs: list, submit) -> Iterator:
    """Results of `submit(actor, job)` for every job, as they finish; one job in flight per actor,
    the next going to whichever actor finishes first."""
    pending = list(jobs)
    running = {}
    for a in actors:
        if pending:
            running[submit(a, pending.pop(0))] = a
    while running:
        done, _ = ray.wait(list(running), num_returns=1)
        a = running.pop(done[0])
        if pending:
            running[submit(a, pending.pop(0))] = a
        yield ray.get(done[0])


def ray_round_results(cfg: Config, spec, jobs: list[tuple[int, int]], workers: int,
                      address: str | None, make_plan) -> Iterator[tuple[int, list[dict]]]:
    """(round_index, attempts) of every (round_index, seed) job, in the order the rounds finish,
    from `workers` actors of cfg.runtime.threads // workers threads each (see ray_session), each
    planning with `make_plan(cfg, spec.target)` (a module-level function: trials.PlannerFactory)."""
    if workers < 1:
        raise InputError(f"--workers {workers}: must be at least 1")
    threads = max(1, cfg.runtime.threads // workers)
    with ray_session(address, workers * threads) as ray:
        cfg_ref, spec_ref = ray.put(cfg), ray.put(spec)   # once, for every actor
        actor = ray.remote(num_cpus=threads)(RoundWorker)
        actors = [actor.remote(cfg_ref, spec_ref, threads, make_plan) for _ in range(min(workers, len(jobs)))]
        yield from _drain(ray, actors, jobs, lambda a, job: a.run.remote(*job))


def ray_map_unordered(fn, jobs: list, workers: int, address: str | None = None) -> Iterator:
    """fn(job) of every job, in the order they finish, from `workers` one-CPU actors (gen-grasp-data's
    scenes; `fn` a module-level function, as for a process pool)."""
    if workers < 1:
        raise InputError(f"--workers {workers}: must be at least 1")
    with ray_session(address, workers) as ray:
        actor = ray.remote(num_cpus=1)(CallWorker)
        actors = [actor.remote(fn) for _ in range(min(workers, len(jobs)))]
        yield from _drain(ray, actors, jobs, lambda a, job: a.run.remote(job))


def ray_recorded_frames(cfg: Config, indices: list[int], scene_type: str, num_objects: int, seed: int, split: str,
                        workers: int, address: str | None = None) -> Iterator:
    """(index, frame) of `record`'s scenes `indices`, as they finish, from `workers` one-CPU
    actors each holding one World; the frames come back to the driver, which writes them."""
    if workers < 1:
        raise InputError(f"--workers {workers}: must be at least 1")
    with ray_session(address, workers) as ray:
        actor = ray.remote(num_cpus=1)(RecordWorker)
        cfg_ref = ray.put(cfg)
        actors = [actor.remote(cfg_ref, seed, scene_type, num_objects, split)
                  for _ in range(min(workers, len(indices)))]
        yield from _drain(ray, actors, list(indices), lambda a, i: a.run.remote(i))
