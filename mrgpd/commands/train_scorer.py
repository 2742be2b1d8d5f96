"""`mrgpd train-scorer`: train the CNN grasp scorer on `gen-grasp-data` shards.

Writes runs/... (log.jsonl, last.ckpt, best_fp16.pt, report.json) and copies the best
fp16 weights to mrgpd/weights/ (or --weights-out), where `load_scorer` finds them.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from .common import add_moved_flags, check_output_path, write_json


def add_arguments(parser) -> None:
    parser.add_argument("--data", required=True, help="folder of shard_*.npz (from mrgpd gen-grasp-data)")
    parser.add_argument("--out", default="runs/scorer", help="run folder (checkpoints, log)")
    parser.add_argument("--epochs", type=int, default=40, help="total epochs (a resumed run continues to this)")
    parser.add_argument("--resume", default=None, metavar="CKPT", help="continue from a last.ckpt")
    parser.add_argument("--time-limit", type=float, default=0.0, metavar="MIN",
                        help="stop after the epoch that passes this many minutes (0 = none)")
    parser.add_argument("--weights-out", default=None,
                        help="where the fp16 weights go (default: the shipped mrgpd/weights/ file)")
    parser.add_argument("--json", default=None, metavar="PATH", help="also write the report JSON here")
    add_moved_flags(parser, {"--batch-size": "train_scorer.batch_size", "--lr": "train_scorer.lr",
                             "--label": "train_scorer.label", "--threads": "runtime.threads",
                             "--channels": "descriptors.channels"})


def run(args, cfg) -> int:
    import torch

    from ..scoring.cnn import default_weights_path
    from ..scoring.dataset import load_shards
    from ..scoring.train import TrainSettings, train_scorer
    from ..torch_utils import pick_device

    if args.epochs < 1:
        raise InputError(f"--epochs: must be at least 1, got {args.epochs}")
    hyper = cfg.train_scorer

    check_output_path(args.out, "--out", folder=True)
    check_output_path(args.json, "--json")
    check_output_path(args.weights_out, "--weights-out")
    torch.set_num_threads(cfg.runtime.threads)
    data = load_shards(args.data, hyper.label)
    C, S = data["images"].shape[1:3]
    want = cfg.descriptors.channels
    if want == 3 and C == 15:
        # GPD's 3-channel image is view 0's normals: channels 0-2 of the 15-channel image.
        data["images"] = np.ascontiguousarray(data["images"][:, :3])
        C = 3
    if (C, S) != (want, cfg.descriptors.image_size):
        raise InputError(f"{args.data}: images are {C}-channel {S}px, but {want}-channel "
                         f"{cfg.descriptors.image_size}px are wanted (descriptors.channels)")
    summary_path = Path(args.data) / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    summary.pop("config", None)
    summary["training_label"] = hyper.label
    settings = TrainSettings(epochs=args.epochs, hyper=hyper, precision=cfg.runtime.precision,
                             time_limit_s=60.0 * args.time_limit)
    weights_out = Path(args.weights_out) if args.weights_out else default_weights_path(C)
    device = pick_device(cfg.runtime.device)
    print(f"training on {len(data['labels'])} samples ({int(data['labels'].sum())} positive) from {args.data}, "
          f"{device.type}, {cfg.runtime.precision}")
    report = train_scorer(data, args.out, settings, weights_out, args.resume, device, summary)
    b, h = report["best"], report["heldout"] or {}
    print(f"held-out test scenes: accuracy {h.get('accuracy', float('nan')):.3f}, precision "
          f"{h.get('precision', float('nan')):.3f}, recall {h.get('recall', float('nan')):.3f}, "
          f"AUC {h.get('auc', float('nan')):.3f} ({h.get('n')} samples; epoch {b.get('epoch')} chosen on "
          f"validation scenes); weights: {weights_out}")
    if args.json:
        write_json(args.json, report)
    return 0
