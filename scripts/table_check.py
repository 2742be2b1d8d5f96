#!/usr/bin/env python
"""Does the planner ever put a hand into the true table? Runs the planner on recorded scenes
(whose world frame has the true table top at z = 0) and counts, per dataset, the scenes whose
support plane was found and the chosen grasps any part of whose open hand (the sampler's boxes,
at the grasp and at the pre-grasp) lies below z = 0.

    python scripts/table_check.py DATASET [DATASET ...] [--limit N] [--set KEY=VALUE ...] [--json OUT]

Prints one line per dataset; exit 0 when no chosen hand went below the table, 1 when one did,
2 on bad input. The view and sensor are whatever the scenes were recorded with (e.g.
`mrgpd record ... --set camera.noise=realsense --set camera.polar_deg=8`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mrgpd import io  # noqa: E402
from mrgpd.candidates.collision import lowest_box_heights  # noqa: E402
from mrgpd.config import load_config  # noqa: E402
from mrgpd.errors import InputError  # noqa: E402
from mrgpd.eval.ground_truth import TABLE_PLANE_WORLD  # noqa: E402
from mrgpd.geometry import backed_off  # noqa: E402
from mrgpd.pipeline import GraspPipeline  # noqa: E402


def lowest_hand_z(poses: np.ndarray, gripper) -> np.ndarray:
    """(N,) world z (m) of the lowest corner of each open hand's boxes (the sampler's), for
    world-frame grasp poses (N,4,4)."""
    if len(poses) == 0:
        return np.zeros(0)
    return lowest_box_heights(poses, gripper, TABLE_PLANE_WORLD).min(axis=1)  # the table is z = 0


def check_dataset(pipeline: GraspPipeline, dataset: str, limit: int | None) -> dict:
    """{scenes, support_found, grasps, below_table, lowest_hand_z_m} of one dataset: the hands
    at the grasp and where the approach starts (candidates.approach_distance back)."""
    scenes = io.list_scenes(dataset)[:limit]
    approach = pipeline.cfg.candidates.approach_distance
    found = grasps = below = 0
    lowest = []
    for path in scenes:
        result = pipeline.run(io.read_scene(path, pipeline.cfg.runtime.max_image_pixels))
        found += bool(result.support is not None and result.support.found)
        poses = result.grasps.poses
        pre = backed_off(poses, approach)
        z = np.minimum(lowest_hand_z(poses, pipeline.gripper), lowest_hand_z(pre, pipeline.gripper))
        grasps += len(z)
        below += int(np.sum(z < 0.0))
        lowest += z.tolist()
    return {"dataset": dataset, "scenes": len(scenes), "support_found": found, "grasps": grasps,
            "below_table": below, "lowest_hand_z_m": min(lowest) if lowest else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--limit", type=int, default=None, help="first N scenes of each dataset")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    try:
        pipeline = GraspPipeline(load_config(None, args.set))
        rows = [check_dataset(pipeline, d, args.limit) for d in args.datasets]
    except InputError as e:
        print(f"table_check: {e}", file=sys.stderr)
        return 2
    for r in rows:
        print(f"{r['dataset']}: support plane {r['support_found']}/{r['scenes']}, {r['below_table']} of "
              f"{r['grasps']} chosen hands below the table (lowest box corner z = {r['lowest_hand_z_m']} m)")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 1 if any(r["below_table"] for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
