"""`mrgpd evaluate DATASET [DATASET ...] --json OUT [--vis DIR]`: offline evaluation over recorded scenes.

A scene that cannot be read is reported and skipped (the JSON's `skipped_scenes`, and exit
status 3 once the results are written), not the end of the run. `scenes_with_ground_truth`
says how many scenes each kind of metric rests on.
"""
from __future__ import annotations

import sys
from pathlib import Path

from ..errors import InputError
from ..progress import progress_bar
from ..support_plane import frame_in_world
from .common import add_pipeline_arguments, apply_pipeline_arguments, check_output_path, sidecar_path, write_json

EXIT_SCENES_SKIPPED = 3


def add_arguments(p) -> None:
    p.add_argument("dataset", nargs="+", help="folders of recorded scene folders (or scene folders), pooled")
    p.add_argument("--json", required=True)
    p.add_argument("--vis", default=None, help="write one picture per scene into this folder")
    add_pipeline_arguments(p)
    p.add_argument("--limit", type=int, default=0, help="evaluate only the first N scenes of each dataset")
    p.add_argument("--segmentation-only", action="store_true", help="segmentation metrics only, no grasps")
    p.add_argument("--report", default=None, metavar="HTML",
                   help="also write the HTML report (PR curves, AP by friction; PNGs beside it), as `mrgpd report`")


def _screen_scenes(scenes, cfg, segmentation_only: bool):
    """(readable scenes, skipped [{scene, error}], ground-truth counts): each scene is read once
    here so that one unreadable scene is skipped with its reason instead of ending the run."""
    from .. import io

    keep, skipped = [], []
    counts = {"instance_masks": 0, "object_poses": 0}
    for path in scenes:
        try:
            frame = io.read_configured_scene(path, cfg)
            if not segmentation_only:
                frame_in_world(frame)  # a frame without extrinsics and no trusted plane: skipped here
        except InputError as e:
            skipped.append({"scene": str(path), "error": str(e)})
            continue
        if segmentation_only and frame.instances is None:
            skipped.append({"scene": str(path), "error": "no instances.png: no segmentation ground truth"})
            continue
        counts["instance_masks"] += frame.instances is not None
        counts["object_poses"] += bool(frame.objects)
        keep.append(path)
    return keep, skipped, counts


def run(args, cfg) -> int:
    from .. import io
    from ..eval.offline import evaluate_scenes
    from ..pipeline import GraspPipeline

    cfg = apply_pipeline_arguments(args, cfg)
    check_output_path(args.json, "--json")
    check_output_path(args.vis, "--vis", folder=True)
    check_output_path(args.report, "--report")
    scenes = []
    for dataset in args.dataset:  # --limit applies to each dataset, so pooled sets stay balanced
        found = io.list_scenes(dataset)
        scenes += found[:args.limit] if args.limit > 0 else found
    scenes, skipped, gt_counts = _screen_scenes(scenes, cfg, args.segmentation_only)
    for s in skipped:
        print(f"mrgpd evaluate: skipped {s['scene']}: {s['error']}", file=sys.stderr)
    if not scenes:
        raise InputError(f"no readable scene among the {len(skipped)} given (first: {skipped[0]['error']})")
    pipeline = GraspPipeline(cfg)
    bar = progress_bar(len(scenes), "scenes", "scene")
    doc = evaluate_scenes(scenes, cfg, pipeline, args.vis, progress=lambda: bar.update(1),
                          grasps=not args.segmentation_only)
    bar.close()
    # What each metric rests on: mask metrics need instances.png, grasp metrics objects.json.
    doc["scenes_with_ground_truth"] = gt_counts
    doc["skipped_scenes"] = skipped
    doc["config"] = cfg.to_dict()
    write_json(args.json, doc)
    if args.report:
        from ..eval.report import write_report

        write_report([Path(args.json)], Path(args.report), lambda p: sidecar_path(p, ".attempts.jsonl"))
    s, g = doc["segmentation"], doc["grasps"]
    print(f"scenes {doc['scenes']} ({gt_counts['instance_masks']} with instance masks, "
          f"{gt_counts['object_poses']} with object poses, {len(skipped)} skipped)  mask AP {s.get('mask_ap')}  "
          f"AP50 {s.get('mask_ap50')}  precision {s.get('precision')}  recall {s.get('recall')}")
    print(f"grasps: top-1 success {g['top1_success']}  AP {g['ap']}  collision-free {g['collision_free']}")
    o = doc.get("observed")
    if o:  # scenes without meshes, judged on their observation alone
        print(f"ground truth: {doc['ground_truth']}  agnostic precision {s.get('agnostic_precision')}  "
              f"recall {s.get('agnostic_recall')}")
        print(f"observed ({o['chosen_grasps']} chosen grasps): one object {o.get('one_object')}  collision-free "
              f"{o.get('collision_free')}  above support {o.get('above_support')}  antipodal {o.get('antipodal')} and "
              f"all four {o.get('all')} (of the {o['counts'].get('antipodal_judged', 0)} the view can judge)")
    return EXIT_SCENES_SKIPPED if skipped else 0
