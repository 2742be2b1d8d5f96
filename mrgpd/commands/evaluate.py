"""`mrgpd evaluate DATASET [DATASET ...] --json OUT [--vis DIR]`: offline evaluation over recorded scenes."""
from __future__ import annotations

from .common import add_pipeline_arguments, apply_pipeline_arguments, write_json


def add_arguments(p) -> None:
    p.add_argument("dataset", nargs="+", help="folders of recorded scene folders (or scene folders), pooled")
    p.add_argument("--json", required=True)
    p.add_argument("--vis", default=None, help="write one picture per scene into this folder")
    add_pipeline_arguments(p)
    p.add_argument("--limit", type=int, default=0, help="evaluate only the first N scenes of each dataset")
    p.add_argument("--segmentation-only", action="store_true", help="segmentation metrics only, no grasps")


def run(args, cfg) -> int:
    from tqdm import tqdm

    from .. import io
    from ..eval.offline import evaluate_scenes
    from ..pipeline import GraspPipeline

    apply_pipeline_arguments(args, cfg)
    scenes = []
    for dataset in args.dataset:  # --limit applies to each dataset, so pooled sets stay balanced
        found = io.list_scenes(dataset)
        scenes += found[:args.limit] if args.limit > 0 else found
    pipeline = GraspPipeline(cfg)
    bar = tqdm(total=len(scenes), desc="scenes", unit="scene")
    doc = evaluate_scenes(scenes, cfg, pipeline, args.vis, progress=lambda: bar.update(1),
                          grasps=not args.segmentation_only)
    bar.close()
    doc["config"] = cfg.to_dict()
    write_json(args.json, doc)
    s, g = doc["segmentation"], doc["grasps"]
    print(f"scenes {doc['scenes']}  mask AP {s.get('mask_ap')}  AP50 {s.get('mask_ap50')}  "
          f"precision {s.get('precision')}  recall {s.get('recall')}")
    print(f"grasps: top-1 success {g['top1_success']}  AP {g['ap']}  collision-free {g['collision_free']}")
    o = doc.get("observed")
    if o:  # scenes without meshes, judged on their observation alone
        print(f"ground truth: {doc['ground_truth']}  agnostic precision {s.get('agnostic_precision')}  "
              f"recall {s.get('agnostic_recall')}")
        print(f"observed ({o['chosen_grasps']} chosen grasps): one object {o.get('one_object')}  collision-free "
              f"{o.get('collision_free')}  above support {o.get('above_support')}  antipodal {o.get('antipodal')} and "
              f"all four {o.get('all')} (of the {o['counts'].get('antipodal_judged', 0)} the view can judge)")
    return 0
