"""The `detect` JSON document of a pipeline result (docs/FORMATS.md, "detect JSON").

What `mrgpd detect` writes and the planner service answers, made in one place.
"""
from __future__ import annotations

import numpy as np

from .geometry import invert

DETECT_STAGES = ("segmentation", "cloud", "candidates", "descriptors", "scoring", "screening", "total")


def detect_document(result, T_world_camera: np.ndarray, frame_out: str, all_grasps: bool) -> dict:
    """The `detect` JSON of a `PipelineResult` (mrgpd.pipeline): the best grasp per target (every
    screened candidate when `all_grasps`), poses in `frame_out` ('world' or 'camera');
    T_world_camera (4,4) is the view's camera pose."""
    grasps = result.candidates if all_grasps else result.grasps
    if frame_out == "camera":
        grasps = grasps.transformed(invert(T_world_camera), "camera")
    labels = result.labels()
    timing = {k: float(result.timing_s.get(k, 0.0)) for k in DETECT_STAGES}
    return {
        "frame": frame_out,
        "T_world_camera": np.asarray(T_world_camera).tolist(),
        "timing_s": timing,
        "objects": [{"instance_id": int(o.instance_id), "label": o.label, "score": float(o.score),
                     "num_points": len(o)} for o in result.objects],
        "grasps": grasps.to_json_list(labels),
    }
