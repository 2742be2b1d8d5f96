"""Validate physics, meshes and hand: a ground-truth top-down grasp on every instance of every
class, alone (at several yaws) and inside packed scenes; reports the success rate per class.

    .venv/bin/python scripts/validate_gt_grasps.py [--yaws 3] [--packed 2] [--json out/validate.json]

The grasp comes from `mrgpd.sim.top_down_grasp` on the ground-truth mesh (approach straight down,
closing across the narrowest horizontal side). In packed scenes the target is grasped first,
with its four neighbours still standing, so collisions with neighbours count as failures.
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mrgpd.config import load_config, with_values  # noqa: E402
from mrgpd.geometry import make_transform, rotation_about_z  # noqa: E402
from mrgpd.sim import World, top_down_grasp  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--yaws", type=int, default=3, help="lone trials per instance (random yaws)")
    ap.add_argument("--packed", type=int, default=2, help="packed scenes per instance")
    ap.add_argument("--neighbours", type=int, default=4)
    ap.add_argument("--split", default="train+test")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    cfg = with_values(load_config(args.config), {"camera.noise": "none"}, "validate_gt_grasps.py")
    rng = np.random.default_rng(args.seed)
    world = World(cfg, rng)
    stats: dict = collections.defaultdict(lambda: {"alone": [], "packed": []})
    t0 = time.perf_counter()
    instances = world.object_set.instances(args.split)
    for spec in instances:
        for _ in range(args.yaws):
            world.reset_scene("packed", specs=[])
            R = rotation_about_z(rng.uniform(0, 2 * np.pi))
            iid = world.add_object(spec, make_transform(R, [0.0, 0.0, -world._lowest_z(spec, R) + 0.001]))
            world.settle()
            T, width = top_down_grasp(world.object_mesh(iid), world.gripper)
            stats[spec.label]["alone"].append(world.execute_grasp(T, width).reason)
        for _ in range(args.packed):
            others = world.object_set.sample(args.split, args.neighbours, rng)
            objs = world.reset_scene("packed", specs=[spec] + others)
            target = next((o for o in objs if o.label == spec.label and o.mesh == spec.mesh_ref), None)
            if target is None:  # could not be placed in the workspace
                continue
            T, width = top_down_grasp(world.object_mesh(target.instance_id), world.gripper)
            out = world.execute_grasp(T, width)
            ok = out.success and out.instance_id == target.instance_id
            stats[spec.label]["packed"].append("success" if ok else
                                               (out.reason if not out.success else "wrong_object"))
    world.close()
    seconds = time.perf_counter() - t0
    report = {}
    print(f"{'class':<10} {'alone':>12} {'packed':>12}  failures")
    tot = {"alone": [0, 0], "packed": [0, 0]}
    for label, d in stats.items():
        row = {}
        for kind in ("alone", "packed"):
            n, k = len(d[kind]), sum(r == "success" for r in d[kind])
            tot[kind][0] += k
            tot[kind][1] += n
            row[kind] = {"trials": n, "successes": k, "rate": k / n if n else None,
                         "failures": dict(collections.Counter(r for r in d[kind] if r != "success"))}
        report[label] = row
        fails = {f"{kind}:{r}": c for kind in ("alone", "packed") for r, c in row[kind]["failures"].items()}
        print(f"{label:<10} {row['alone']['successes']:>5}/{row['alone']['trials']:<3} "
              f"{row['packed']['successes']:>6}/{row['packed']['trials']:<3}  {fails or ''}")
    k = tot["alone"][0] + tot["packed"][0]
    n = tot["alone"][1] + tot["packed"][1]
    overall = {"alone": tot["alone"][0] / max(1, tot["alone"][1]),
               "packed": tot["packed"][0] / max(1, tot["packed"][1]), "overall": k / max(1, n)}
    print(f"alone {overall['alone']:.3f}  packed {overall['packed']:.3f}  overall {overall['overall']:.3f} "
          f"({k}/{n} trials, {len(instances)} instances, {seconds:.0f} s)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"per_class": report, "overall": overall, "seconds": seconds,
                                               "args": vars(args)}, indent=1))
    return 0 if overall["overall"] >= 0.9 else 1


if __name__ == "__main__":
    raise SystemExit(main())
