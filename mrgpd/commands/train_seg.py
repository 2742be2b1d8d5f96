"""`mrgpd train-seg`: train the Mask R-CNN segmenter (from scratch or resumed) and export its weights."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from ..errors import InputError
from .common import add_moved_flags, check_output_path, write_json


def add_arguments(p) -> None:
    p.add_argument("--data", action="append", default=[], metavar="DIR",
                   help="dataset folder of recorded scenes (repeatable)")
    p.add_argument("--coco", default=None, metavar="FILE.json", help="COCO instance annotations (e.g. labelme2coco)")
    p.add_argument("--images", default=None, metavar="DIR", help="image folder of --coco")
    p.add_argument("--out", default="runs/seg", help="run folder: last.pt, log.jsonl, config.yaml")
    p.add_argument("--steps", type=int, default=6000, help="final step (a resumed run continues up to it)")
    p.add_argument("--resume", default=None, metavar="CKPT", help="checkpoint (last.pt) or exported weights file")
    p.add_argument("--val", action="append", default=[], metavar="DIR",
                   help="held-out dataset folder for periodic metrics (repeatable)")
    p.add_argument("--workers", type=int, default=0, help="data-loading worker processes")
    p.add_argument("--classes", default=None,
                   help="comma-separated class names (default: the object set's, then the generic 'object')")
    p.add_argument("--adapt", action="store_true",
                   help="with --resume: change the network to the config's segmentation.input and to the "
                        "training classes (first convolution and class heads adapted; optimiser restarted)")
    p.add_argument("--export", nargs="?", const="", default=None, metavar="PATH",
                   help="write fp16 weights at the end (default path: mrgpd/weights/maskrcnn_preact50.pt); "
                        "with --resume and --steps 0 (or not above the checkpoint's step), only exports")
    p.add_argument("--time-limit", type=float, default=0.0, metavar="MIN",
                   help="stop cleanly (checkpoint written) after the step that passes MIN minutes; "
                        "--resume continues exactly there")
    p.add_argument("--json", default=None, metavar="OUT", help="write the result summary as JSON")
    add_moved_flags(p, {f"--{k.replace('_', '-')}": f"train_seg.{k}" for k in
                        ("batch", "lr", "warmup", "seed", "val_scenes", "val_every", "checkpoint_every")})


def run(args, cfg) -> int:
    import torch

    from ..segmentation.maskrcnn import SHIPPED_WEIGHTS
    from ..segmentation.train import TrainOptions, train_segmentation, training_class_names

    if args.steps < 0 or (args.steps == 0 and not args.resume):
        raise InputError(f"--steps: must be positive (0 only with --resume: export), got {args.steps}")
    if not (0.0 <= args.time_limit < 1e7):
        raise InputError(f"--time-limit: minutes, 0 (none) or positive, got {args.time_limit}")
    if args.workers < 0:
        raise InputError(f"--workers: must not be negative, got {args.workers}")
    if not args.resume and not args.data and not args.coco:
        raise InputError("train-seg: give training data with --data DIR and/or --coco FILE.json --images DIR")

    check_output_path(args.out, "--out", folder=True)
    check_output_path(args.json, "--json")
    check_output_path(args.export or None, "--export")
    torch.set_num_threads(cfg.runtime.threads)
    opts = TrainOptions(
        data=list(args.data), coco=args.coco, images=args.images, out=args.out, steps=args.steps,
        resume=args.resume, val=list(args.val), workers=args.workers,
        export=None if args.export is None else (args.export or str(SHIPPED_WEIGHTS)),
        class_names=[c.strip() for c in args.classes.split(",") if c.strip()] if args.classes else None,
        adapt=args.adapt, time_limit_s=60.0 * args.time_limit,
    )
    if args.adapt and not args.resume:
        raise InputError("--adapt: needs --resume (the network to adapt)")
    if (not opts.resume or opts.adapt) and not opts.class_names:
        opts.class_names = training_class_names(opts, cfg)
    result = train_segmentation(opts, cfg)
    print(f"train-seg: step {result['step']}, {result['seconds_per_step']:.2f} s/step, "
          f"checkpoint {result['checkpoint']}" + (f", exported {result['exported']}" if "exported" in result else ""),
          file=sys.stderr)
    if args.json:
        write_json(args.json, result)
    return 0
