#!/usr/bin/env python
"""Median Mask R-CNN segmentation time per 640x480 frame, bf16 and fp32, on N threads.

    .venv/bin/python scripts/bench_segmentation.py [--scene DIR] [--weights PT] [--runs 10] [--threads 2]

Times `MaskRCNNSegmenter.segment` end to end (resize to the network input, network,
mask pasting at 640x480, thresholds) after one warm-up call per precision. Without
--scene it uses a synthetic frame; without shipped/given weights it times an untrained
network with the score threshold at 0, so that it still returns `max_detections`-bounded
masks (the cost of the heads depends on how many objects pass).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mrgpd.config import Config, with_values  # noqa: E402
from mrgpd.geometry import CameraIntrinsics  # noqa: E402
from mrgpd.io import read_scene  # noqa: E402
from mrgpd.segmentation.maskrcnn import (SHIPPED_WEIGHTS, MaskRCNNSegmenter, arch_from_config,  # noqa: E402
                                        build_maskrcnn, save_weights)
from mrgpd.types import RGBDFrame  # noqa: E402


def synthetic_frame(seed: int = 0) -> RGBDFrame:
    rng = np.random.default_rng(seed)
    color = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    return RGBDFrame(color, np.full((480, 640), 0.6, np.float32), CameraIntrinsics(640, 480, 540, 540, 320, 240),
                     np.eye(4))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--scene", default=None, help="a recorded scene folder (640x480)")
    ap.add_argument("--weights", default=None, help="weights file (default: the shipped one, if present)")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-detections", type=int, default=None,
                    help="cap the masks per frame (an untrained net returns the cap; a trained one finds ~5 objects)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    frame = read_scene(args.scene) if args.scene else synthetic_frame()
    weights = Path(args.weights) if args.weights else (SHIPPED_WEIGHTS if SHIPPED_WEIGHTS.exists() else None)
    result = {"frame": f"{frame.shape[1]}x{frame.shape[0]}", "threads": args.threads, "runs": args.runs,
              "weights": str(weights) if weights else "untrained (score_thresh 0)",
              "max_detections": args.max_detections, "median_s": {}, "detections": {}}
    model = names = None
    for precision in ("bf16", "fp32"):
        values = {"runtime.precision": precision, "runtime.device": "cpu"}
        if args.max_detections is not None:
            values["segmentation.max_detections"] = args.max_detections
        if not weights:
            values["segmentation.score_thresh"] = 0.0  # an untrained net: every detection counts
        cfg = with_values(Config(), values, "bench_segmentation.py")
        if weights:
            seg = MaskRCNNSegmenter(cfg, weights=weights)
        else:
            if model is None:
                names = [f"class_{i}" for i in range(10)]
                with torch.random.fork_rng():
                    torch.manual_seed(0)
                    model = build_maskrcnn(len(names) + 1, cfg.segmentation)
            tmp = Path(tempfile.mkdtemp()) / "untrained.pt"  # load as shipped weights would be
            save_weights(tmp, model, names, arch_from_config(cfg.segmentation))
            seg = MaskRCNNSegmenter(cfg, weights=tmp)
        out = seg.segment(frame)  # warm-up (oneDNN kernel selection)
        times = []
        for _ in range(args.runs):
            t0 = time.perf_counter()
            out = seg.segment(frame)
            times.append(time.perf_counter() - t0)
        result["median_s"][precision] = statistics.median(times)
        result["detections"][precision] = len(out)
        print(f"{precision}: median {statistics.median(times):.3f} s per frame over {args.runs} runs "
              f"(min {min(times):.3f}), {len(out)} masks", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
