"""Pieces the subcommands share: JSON output, the detect result document, target parsing."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..config import Config


def add_pipeline_arguments(p) -> None:
    """--segmenter and --no-screening: the stage choices detect, evaluate, sim-trials and demo share."""
    p.add_argument("--segmenter", choices=("maskrcnn", "oracle", "geometric"), default=None,
                   help="segmentation.kind for this run (default from the config: maskrcnn)")
    p.add_argument("--no-screening", action="store_true", help="assign grasps to the nearest object instead")
    p.add_argument("--workspace", default=None, metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                   help="world-frame box (m) grasp targets must lie in; points outside stay obstacles "
                        "(perception.workspace)")


def apply_pipeline_arguments(args, cfg: Config) -> None:
    if args.segmenter:
        cfg.segmentation.kind = args.segmenter
    if args.no_screening:
        cfg.screening.enabled = False
    if getattr(args, "workspace", None):
        from ..config import parse_workspace
        cfg.perception.workspace = parse_workspace(args.workspace, "--workspace")


def parse_targets(text: str | None):
    """'mug' -> 'mug'; 'mug,bowl' -> ['mug', 'bowl'] (a grasping order); None -> None."""
    if not text:
        return None
    parts = [t.strip() for t in text.split(",") if t.strip()]
    return parts[0] if len(parts) == 1 else parts


def sidecar_path(json_out: str | Path, suffix: str) -> Path:
    """CONTRACTS' `OUT<suffix>` beside a JSON result: r.json -> r<suffix> (e.g. r.attempts.jsonl)."""
    p = Path(json_out)
    return p.with_name((p.stem if p.suffix == ".json" else p.name) + suffix)


def write_json(path: str | Path, doc: dict) -> Path:
    """Write JSON atomically (a reader never sees half a file)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    from ..io import atomic_write_bytes

    atomic_write_bytes(p, json.dumps(doc, indent=1).encode())
    return p


def detect_document(result, T_world_camera: np.ndarray, frame_out: str, all_grasps: bool) -> dict:
    """The `detect` JSON of CONTRACTS section 5 from a PipelineResult."""
    from ..geometry import invert

    grasps = result.candidates if all_grasps else result.grasps
    if frame_out == "camera":
        grasps = grasps.transformed(invert(T_world_camera), "camera")
    labels = result.labels()
    timing = {k: float(result.timing_s.get(k, 0.0)) for k in
              ("segmentation", "cloud", "candidates", "descriptors", "scoring", "screening", "total")}
    return {
        "frame": frame_out,
        "T_world_camera": np.asarray(T_world_camera).tolist(),
        "timing_s": timing,
        "objects": [{"instance_id": int(o.instance_id), "label": o.label, "score": float(o.score),
                     "num_points": len(o)} for o in result.objects],
        "grasps": grasps.to_json_list(labels),
        "support_plane": None if result.support is None else result.support.to_json(),
    }


def config_dict(cfg: Config) -> dict:
    return cfg.to_dict()
