"""Training of the CNN scorer on `mrgpd gen-grasp-data` shards.

Held-out data are whole scenes (every `holdout_every`-th scene index), so no view
of a held-out scene is seen in training. Each epoch ends with the held-out
accuracy, precision and recall (threshold 0.5); `last.ckpt` (model, optimiser,
epoch, best so far) is written every epoch and `--resume` continues from it; the
best epoch by held-out accuracy is written as fp16 weights.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..errors import InputError
from .cnn import LeNetScorerNet, save_weights, to_float_batch


@dataclass
class TrainSettings:
    epochs: int = 40
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    holdout_every: int = 10          # scenes with index % holdout_every == 0 are held out
    precision: str = "bf16"          # bf16 autocast | fp32
    time_limit_s: float = 0.0        # stop after the epoch that passes this (0 = no limit)
    seed: int = 0


def binary_metrics(prob: np.ndarray, labels: np.ndarray, threshold: float = 0.5) -> dict:
    """accuracy, precision, recall (positive = label 1) of probabilities `prob` at `threshold`."""
    pred = prob >= threshold
    y = labels.astype(bool)
    tp, fp, fn = int(np.sum(pred & y)), int(np.sum(pred & ~y)), int(np.sum(~pred & y))
    return {"accuracy": float(np.mean(pred == y)) if len(y) else float("nan"),
            "precision": tp / (tp + fp) if tp + fp else 0.0,
            "recall": tp / (tp + fn) if tp + fn else 0.0,
            "n": int(len(y)), "positives": int(y.sum())}


def split_by_scene(scene: np.ndarray, holdout_every: int) -> tuple[np.ndarray, np.ndarray]:
    """(train indices, held-out indices): held out are the samples of scenes index % holdout_every == 0."""
    held = (scene % holdout_every) == 0
    return np.flatnonzero(~held), np.flatnonzero(held)


def predict(net: nn.Module, images: np.ndarray, idx: np.ndarray, device: torch.device, precision: str,
            batch_size: int = 512) -> np.ndarray:
    """Probabilities for images[idx] (uint8)."""
    net.eval()
    out = np.empty(len(idx))
    with torch.inference_mode(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
        for s in range(0, len(idx), batch_size):
            x = to_float_batch(images[idx[s:s + batch_size]], device)
            out[s:s + len(x)] = torch.sigmoid(net(x).float()).cpu().numpy()
    return out


def train_scorer(data: dict, out_dir: str | Path, settings: TrainSettings, weights_out: str | Path,
                 resume: str | Path | None = None, device: torch.device | None = None,
                 data_summary: dict | None = None, log=print) -> dict:
    """Train on `data` (load_shards' dict); returns the final report (also written to out_dir/report.json)."""
    device = device or torch.device("cpu")
    images, labels, scene = data["images"], data["labels"].astype(np.float32), data["scene"]
    if images.ndim != 4 or images.dtype != np.uint8:
        raise InputError(f"data: images must be (N,C,S,S) uint8, got {images.shape} {images.dtype}")
    tr, va = split_by_scene(scene, settings.holdout_every)
    if len(tr) == 0 or len(va) == 0:
        raise InputError(f"data: need scenes for both training and held-out (holdout_every={settings.holdout_every}); "
                         f"got {len(tr)} training and {len(va)} held-out samples")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    C, S = images.shape[1], images.shape[2]
    torch.manual_seed(settings.seed)
    rng = np.random.default_rng(settings.seed)
    net = LeNetScorerNet(C, S).to(device)
    opt = torch.optim.AdamW(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=settings.epochs)
    start_epoch, best, history = 0, {"accuracy": -1.0}, []
    if resume:
        rp = Path(resume)
        if not rp.exists():
            raise InputError(f"--resume {rp}: checkpoint not found")
        ck = torch.load(rp, map_location="cpu", weights_only=False)
        if (ck.get("channels"), ck.get("image_size")) != (C, S):
            raise InputError(f"--resume {rp}: checkpoint is for {ck.get('channels')}x{ck.get('image_size')} images, "
                             f"data are {C}x{S}")
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        start_epoch, best, history = ck["epoch"], ck["best"], ck["history"]
        rng = np.random.default_rng([settings.seed, start_epoch])
        log(f"resumed from {rp} at epoch {start_epoch}")
    pos_frac = float(labels[tr].mean())
    loss_fn = nn.BCEWithLogitsLoss()
    t0 = time.perf_counter()
    autocast = dict(device_type=device.type, dtype=torch.bfloat16, enabled=settings.precision == "bf16")
    for epoch in range(start_epoch, settings.epochs):
        net.train()
        order = rng.permutation(tr)
        total, seen = 0.0, 0
        for s in range(0, len(order), settings.batch_size):
            idx = np.sort(order[s:s + settings.batch_size])
            x = to_float_batch(images[idx], device)
            y = torch.from_numpy(labels[idx]).to(device)
            with torch.autocast(**autocast):
                logits = net(x)
            loss = loss_fn(logits.float(), y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
            seen += len(idx)
        sched.step()
        prob = predict(net, images, va, device, settings.precision)
        m = binary_metrics(prob, labels[va])
        m.update(epoch=epoch + 1, train_loss=total / max(seen, 1), seconds=round(time.perf_counter() - t0, 1),
                 lr=float(opt.param_groups[0]["lr"]))
        history.append(m)
        log(json.dumps(m))
        with open(out_dir / "log.jsonl", "a") as f:
            f.write(json.dumps(m) + "\n")
        if m["accuracy"] > best["accuracy"]:
            best = dict(m)
            meta = {"heldout": best, "train_samples": int(len(tr)), "heldout_samples": int(len(va)),
                    "train_positive_fraction": pos_frac, "data": data_summary or {},
                    "holdout": f"scenes with index % {settings.holdout_every} == 0"}
            save_weights(out_dir / "best_fp16.pt", net, meta)
        torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "epoch": epoch + 1, "best": best, "history": history, "channels": C, "image_size": S},
                   out_dir / "last.ckpt")
        if settings.time_limit_s and time.perf_counter() - t0 > settings.time_limit_s:
            log(f"time limit reached after epoch {epoch + 1}")
            break
    best_path = out_dir / "best_fp16.pt"
    if best_path.exists():
        Path(weights_out).parent.mkdir(parents=True, exist_ok=True)
        Path(weights_out).write_bytes(best_path.read_bytes())
    report = {"best": best, "epochs_run": len(history), "weights": str(weights_out),
              "train_samples": int(len(tr)), "heldout_samples": int(len(va))}
    (out_dir / "report.json").write_text(json.dumps(report, indent=1))
    return report
