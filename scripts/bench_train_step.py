#!/usr/bin/env python
"""Median Mask R-CNN training-step time: a batch of 2 at 320x240 (the config's input size).

    .venv/bin/python scripts/bench_train_step.py [--data DIR] [--steps 10] [--warmup 2] [--threads 2]
        [--workers 0] [--config FILE] [--set segmentation.KEY=VALUE ...]

One step is what `mrgpd train-seg` does per step: the next batch from the data loader,
forward under `runtime.precision` autocast (its sparse-backward RoIAlign), backward, gradient
clipping, fused AdamW (`--input-scale`: progressive resizing's smaller steps). Printed: the
median and spread of N steps after `--warmup` unmeasured ones, the median wait for data
within the step, and every setting that changes the cost (input mode, proposal and RoI
sample counts, weight standardisation, channels-last, the cache, workers, threads).
Without --data it uses the shipped scene tests/fixtures/scene_packed (repeated, with the
training augmentation, so each step sees a different image). The network is built from
scratch (or from --resume): weights do not change the cost.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mrgpd.config import load_config  # noqa: E402
from mrgpd.errors import InputError  # noqa: E402
from mrgpd.segmentation import GENERIC_CLASS  # noqa: E402
from mrgpd.segmentation.datasets import Augment, SceneFolderSource, SegmentationDataset, collate  # noqa: E402
from mrgpd.segmentation.maskrcnn import arch_from_config, build_maskrcnn  # noqa: E402
from mrgpd.segmentation.roi_align import use_trainable_roi_align  # noqa: E402
from mrgpd.segmentation.train import make_optimizer, object_set_class_names, set_input_scale  # noqa: E402
from mrgpd.torch_utils import autocast  # noqa: E402

COST_KEYS = ("input", "depth_normals", "norm", "weight_std", "channels_last", "input_width", "input_height",
             "rpn_pre_nms_top_n_train", "rpn_post_nms_top_n_train", "rpn_batch_size_per_image",
             "box_batch_size_per_image", "mask_head_channels", "mask_head_layers", "train_cache")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--data", action="append", default=[], help="dataset folder of recorded scenes (repeatable)")
    ap.add_argument("--steps", type=int, default=10, help="measured steps")
    ap.add_argument("--warmup", type=int, default=2, help="unmeasured steps first")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workers", type=int, default=0, help="data-loading worker processes")
    ap.add_argument("--config", default=None)
    ap.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE")
    ap.add_argument("--input-scale", type=float, default=1.0,
                    help="train at this fraction of the input size (progressive resizing's low-res steps)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.steps < 1 or args.warmup < 0 or args.batch < 1:
        raise SystemExit("bench_train_step: --steps >= 1, --warmup >= 0, --batch >= 1")
    try:
        cfg = load_config(args.config, args.overrides)
    except InputError as e:
        raise SystemExit(f"bench_train_step: {e}")
    torch.set_num_threads(args.threads)
    seg = cfg.segmentation
    data = args.data or [str(ROOT / "tests" / "fixtures" / "scene_packed")]
    classes = (object_set_class_names(cfg) or []) + [GENERIC_CLASS]
    arch = arch_from_config(seg)
    total = args.warmup + args.steps
    with tempfile.TemporaryDirectory() as tmp:
        if seg.train_cache == "temp":  # a fresh cache for this run: the warm-up steps fill it
            seg.train_cache = tmp
        ds = SegmentationDataset([SceneFolderSource(data, classes)], seg.input_width, seg.input_height,
                                 augment=Augment(), seed=0, length=total * args.batch, input_mode=seg.input,
                                 depth_normals=arch.get("depth_normals", False), depth_range=seg.depth_range,
                                 cache_dir=seg.train_cache or None)
        loader = torch.utils.data.DataLoader(ds, batch_size=args.batch, collate_fn=collate, shuffle=False,
                                             num_workers=args.workers)
        torch.manual_seed(0)
        model = build_maskrcnn(len(classes) + 1, seg)
        use_trainable_roi_align(model)
        set_input_scale(model, seg, args.input_scale)
        model.train()
        params = [p for p in model.parameters() if p.requires_grad]
        opt = make_optimizer(params, cfg)
        step_s, wait_s, losses = [], [], []
        t_prev = time.perf_counter()
        for i, (images, targets) in enumerate(loader):
            t_data = time.perf_counter()
            with autocast(torch.device("cpu"), cfg.runtime.precision):
                out = model(images, targets)
            loss = sum(v.float() for v in out.values())
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 5.0)
            opt.step()
            t_end = time.perf_counter()
            if i >= args.warmup:
                step_s.append(t_end - t_prev)
                wait_s.append(t_data - t_prev)
                losses.append(float(loss.detach()))
            t_prev = time.perf_counter()
    result = {
        "median_step_s": statistics.median(step_s), "min_step_s": min(step_s), "max_step_s": max(step_s),
        "median_data_wait_s": statistics.median(wait_s), "steps": args.steps, "warmup": args.warmup,
        "batch": args.batch, "threads": args.threads, "input_scale": args.input_scale, "workers": args.workers,
        "precision": cfg.runtime.precision, "data": data, "images": len(ds.sources[0]),
        "segmentation": {k: getattr(seg, k) for k in COST_KEYS}, "losses_finite": all(map(lambda x: x == x, losses)),
        "torch": torch.__version__,
    }
    print(json.dumps(result, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
