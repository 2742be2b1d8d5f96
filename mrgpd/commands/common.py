"""Pieces the subcommands share: JSON output, side-file names, target parsing, stage flags."""
from __future__ import annotations

import json
from pathlib import Path

from ..config import Config


def add_pipeline_arguments(p) -> None:
    """--segmenter and --no-screening: the stage choices detect, evaluate, sim-trials and demo share."""
    p.add_argument("--segmenter", choices=("maskrcnn", "oracle", "geometric"), default=None,
                   help="segmentation.kind for this run (default from the config: maskrcnn)")
    p.add_argument("--no-screening", action="store_true", help="assign grasps to the nearest object instead")


def apply_pipeline_arguments(args, cfg: Config) -> None:
    if args.segmenter:
        cfg.segmentation.kind = args.segmenter
    if args.no_screening:
        cfg.screening.enabled = False


def parse_targets(text: str | None):
    """'mug' -> 'mug'; 'mug,bowl' -> ['mug', 'bowl'] (a grasping order); None -> None."""
    if not text:
        return None
    parts = [t.strip() for t in text.split(",") if t.strip()]
    return parts[0] if len(parts) == 1 else parts


def sidecar_path(json_out: str | Path, suffix: str) -> Path:
    """A side file beside a JSON result (docs/FORMATS.md): r.json -> r<suffix> (e.g. r.attempts.jsonl)."""
    p = Path(json_out)
    return p.with_name((p.stem if p.suffix == ".json" else p.name) + suffix)


def write_json(path: str | Path, doc: dict) -> Path:
    """Write JSON atomically (a reader never sees half a file)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    from ..io import atomic_write_bytes  # here: mrgpd.io loads OpenCV, which `mrgpd --help` does not need

    atomic_write_bytes(p, json.dumps(doc, indent=1).encode())
    return p


def config_dict(cfg: Config) -> dict:
    return cfg.to_dict()


def plan_of(result):
    """A PipelineResult as the trial loop's `Plan` (mrgpd.eval.trials)."""
    from ..eval.trials import Plan  # here: the trial loop loads PyBullet, which most subcommands do not need

    return Plan(result.grasps, result.grasps_depth_tolerant, result.labels(), result.timing_s)


def pipeline_plan(cfg: Config, target=None):
    """The trial loop's planner factory (eval.trials.PlannerFactory): a GraspPipeline built from
    `cfg`, planning for `target`. Module-level, so that spawned trial workers can import it."""
    from ..pipeline import GraspPipeline

    pipeline = GraspPipeline(cfg)
    return lambda frame: plan_of(pipeline.run(frame, target))
