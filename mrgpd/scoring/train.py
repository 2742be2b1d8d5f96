"""Training of the CNN scorer on `mrgpd gen-grasp-data` shards.

Held-out data are whole scenes, so no view of a held-out scene is seen in
training: scene index % holdout_every == 0 is the validation set (it picks the
epoch), == holdout_every // 2 the test set (its figures are the ones reported, free
of that selection). Each epoch ends with accuracy, precision, recall (threshold
0.5) and ROC AUC on both; `last.ckpt` (model, optimiser, epoch, best so
far) is written every epoch and `--resume` continues from it; the best epoch by
validation accuracy is written as fp16 weights.
"""
from __future__ import annotations

import io
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.stats import rankdata
from torch import nn

from ..config import TrainScorerConfig
from ..errors import InputError
from ..io import append_text, atomic_write_bytes, atomic_write_text, read_bytes_limited
from ..progress import progress_bar
from ..torch_utils import MAX_TORCH_FILE_BYTES, autocast, save_atomic
from .cnn import LeNetScorerNet, save_weights, to_float_batch


@dataclass(frozen=True)
class TrainSettings:
    """One run: the config's train_scorer section, its precision, and the command's counts."""
    epochs: int
    hyper: TrainScorerConfig = field(default_factory=TrainScorerConfig)
    precision: str = "auto"          # auto | bf16 autocast | fp32 (torch_utils.resolve_precision)
    time_limit_s: float = 0.0        # stop after the epoch that passes this (0 = no limit)


def binary_metrics(prob: np.ndarray, labels: np.ndarray, threshold: float = 0.5) -> dict:
    """accuracy, precision, recall (positive = label 1) of probabilities `prob` at `threshold`."""
    pred = prob >= threshold
    y = labels.astype(bool)
    tp, fp, fn = int(np.sum(pred & y)), int(np.sum(pred & ~y)), int(np.sum(~pred & y))
    return {"accuracy": float(np.mean(pred == y)) if len(y) else float("nan"),
            "precision": tp / (tp + fp) if tp + fp else 0.0,
            "recall": tp / (tp + fn) if tp + fn else 0.0,
            "auc": roc_auc(prob, y),
            "n": int(len(y)), "positives": int(y.sum())}


def roc_auc(prob: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (the chance a random positive outscores a random negative; ties half)."""
    y = labels.astype(bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(prob)
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def split_by_scene(scene: np.ndarray, holdout_every: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(train, validation, test) sample indices by scene index: validation scene % holdout_every == 0,
    test scene % holdout_every == holdout_every // 2, train the rest."""
    r = scene % holdout_every
    val, test = r == 0, r == holdout_every // 2
    return np.flatnonzero(~val & ~test), np.flatnonzero(val), np.flatnonzero(test)


def predict(net: nn.Module, images: np.ndarray, idx: np.ndarray, device: torch.device, precision: str,
            batch_size: int = 512) -> np.ndarray:
    """Probabilities for images[idx] (uint8)."""
    net.eval()
    out = np.empty(len(idx))
    with torch.inference_mode(), autocast(device, precision):
        for s in range(0, len(idx), batch_size):
            x = to_float_batch(images[idx[s:s + batch_size]], device, channels_last=True)
            out[s:s + len(x)] = torch.sigmoid(net(x).float()).cpu().numpy()
    return out


CHECKPOINT_KEYS = ("model", "optimizer", "epoch", "best", "history", "channels", "image_size")


def load_checkpoint(path: Path) -> dict:
    """A training checkpoint (last.ckpt), read as data only: `weights_only=True` unpickles
    tensors, dicts, lists, strings and numbers, never code, so a crafted file cannot run anything."""
    if not path.is_file():
        raise InputError(f"--resume {path}: checkpoint not found")
    try:
        ck = torch.load(io.BytesIO(read_bytes_limited(path, MAX_TORCH_FILE_BYTES, "checkpoint")),
                        map_location="cpu", weights_only=True)
    except InputError:
        raise
    except Exception as e:  # a foreign pickle (one that needs code), truncated or not a torch file
        raise InputError(f"--resume {path}: not an mrgpd scorer checkpoint (refused or unreadable: "
                         f"{type(e).__name__})") from None
    if not isinstance(ck, dict) or any(k not in ck for k in CHECKPOINT_KEYS):
        raise InputError(f"--resume {path}: not an mrgpd scorer checkpoint (needs {', '.join(CHECKPOINT_KEYS)})")
    _check_fields(ck, f"--resume {path}: field")
    return ck


# Epochs a checkpoint may have run: the shipped scorer took 40; 10^5 is no run anyone makes.
MAX_CHECKPOINT_EPOCH = 100_000


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_fields(ck: dict, where: str) -> None:
    """One-line InputErrors naming the field of a checkpoint with the right keys but values that
    train_scorer never writes: the epoch count must match the history it carries, metrics be numbers."""
    model = ck["model"]
    if not isinstance(model, dict) or not model or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in model.items()):
        raise InputError(f"{where} 'model': expected a mapping of parameter names to tensors")
    opt = ck["optimizer"]
    if not (isinstance(opt, dict) and isinstance(opt.get("state"), dict) and isinstance(opt.get("param_groups"), list)):
        raise InputError(f"{where} 'optimizer': expected an optimiser state (state, param_groups)")
    for key, top in (("channels", 15), ("image_size", 1024)):
        if not _is_int(ck[key]) or not 1 <= ck[key] <= top:
            raise InputError(f"{where} '{key}': expected an integer from 1 to {top}, got {ck[key]!r}")
    epoch, history, best = ck["epoch"], ck["history"], ck["best"]
    if not _is_int(epoch) or not 0 <= epoch <= MAX_CHECKPOINT_EPOCH:
        raise InputError(f"{where} 'epoch': expected an integer from 0 to {MAX_CHECKPOINT_EPOCH}, got {epoch!r}")
    if not isinstance(history, list) or not all(isinstance(m, dict) for m in history) or len(history) != epoch:
        raise InputError(f"{where} 'history': expected one mapping per epoch run ({epoch}), got "
                         f"{len(history) if isinstance(history, list) else type(history).__name__}")
    if not isinstance(best, dict):
        raise InputError(f"{where} 'best': expected a mapping (the best epoch's metrics)")
    if "epoch" in best and not (_is_int(best["epoch"]) and 1 <= best["epoch"] <= epoch):
        raise InputError(f"{where} 'best': its epoch {best['epoch']!r} is not one of the {epoch} run")
    for part in ("val", "test"):  # compared and printed as numbers
        metrics = best.get(part, {})
        if not isinstance(metrics, dict) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for k, v in metrics.items()
                if k in ("accuracy", "precision", "recall", "auc")):
            raise InputError(f"{where} 'best': '{part}' must map accuracy, precision, recall and auc to numbers")


def _resume(path: Path, net: nn.Module, opt, channels: int, size: int) -> tuple[int, dict, list]:
    """Load a last.ckpt into `net` and `opt`; returns (epochs done, best epoch's record, history)."""
    ck = load_checkpoint(path)
    if (ck.get("channels"), ck.get("image_size")) != (channels, size):
        raise InputError(f"--resume {path}: checkpoint is for {ck.get('channels')}x{ck.get('image_size')} images, "
                         f"data are {channels}x{size}")
    try:  # tensor shapes and optimiser groups: what only this network can tell
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
    except (RuntimeError, ValueError, KeyError, TypeError) as e:
        first = str(e).split("\n\t")[1] if "\n\t" in str(e) else (str(e).splitlines() or [type(e).__name__])[0]
        raise InputError(f"--resume {path}: fields 'model'/'optimizer' do not fit the scorer network "
                         f"({first.strip()[:200]})") from None
    return ck["epoch"], ck["best"], ck["history"]


def _train_epoch(net: nn.Module, opt, loss_fn, images: np.ndarray, labels: np.ndarray, order: np.ndarray,
                 settings: TrainSettings, device, bar) -> float:
    """One pass over the training samples in `order` (indices, in batches of the config's
    batch_size, each batch sorted); returns the mean training loss."""
    net.train()
    total, seen = 0.0, 0
    for s in range(0, len(order), settings.hyper.batch_size):
        idx = np.sort(order[s:s + settings.hyper.batch_size])
        x = to_float_batch(images[idx], device, channels_last=True)
        y = torch.from_numpy(labels[idx]).to(device)
        with autocast(device, settings.precision):
            logits = net(x)
        loss = loss_fn(logits.float(), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        total += loss.item() * len(idx)
        seen += len(idx)
        bar.update(1)
    return total / max(seen, 1)


def train_scorer(data: dict, out_dir: str | Path, settings: TrainSettings, weights_out: str | Path,
                 resume: str | Path | None = None, device: torch.device | None = None,
                 data_summary: dict | None = None, log=print) -> dict:
    """Train on `data` (load_shards' dict); returns the final report (also written to out_dir/report.json)."""
    device = device or torch.device("cpu")
    images, labels, scene = data["images"], data["labels"].astype(np.float32), data["scene"]
    if images.ndim != 4 or images.dtype != np.uint8:
        raise InputError(f"data: images must be (N,C,S,S) uint8, got {images.shape} {images.dtype}")
    tr, va, te = split_by_scene(scene, settings.hyper.holdout_every)
    if len(tr) == 0 or len(va) == 0 or len(te) == 0:
        raise InputError(f"data: need scenes for training, validation and test (holdout_every="
                         f"{settings.hyper.holdout_every}); got {len(tr)}, {len(va)} and {len(te)} samples")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    C, S = images.shape[1], images.shape[2]
    torch.manual_seed(settings.hyper.seed)
    rng = np.random.default_rng(settings.hyper.seed)
    net = LeNetScorerNet(C, S).to(device).to(memory_format=torch.channels_last)   # oneDNN's fast layout
    opt = torch.optim.AdamW(net.parameters(), lr=settings.hyper.lr, weight_decay=settings.hyper.weight_decay)
    start_epoch, best, history = 0, {}, []
    if resume:
        start_epoch, best, history = _resume(Path(resume), net, opt, C, S)
        rng = np.random.default_rng([settings.hyper.seed, start_epoch])
        log(f"resumed from {resume} at epoch {start_epoch}")
    pos_frac = float(labels[tr].mean())
    # Weight positives so both classes count alike (the as-placed labels are not balanced).
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=torch.tensor((1 - pos_frac) / max(pos_frac, 1e-6), device=device))
    t0 = time.perf_counter()
    steps_per_epoch = -(-len(tr) // settings.hyper.batch_size)
    bar = progress_bar(settings.epochs * steps_per_epoch, "train-scorer", "step",
                       initial=start_epoch * steps_per_epoch)

    def say(text: str) -> None:  # epoch lines above the bar, not through it
        with bar.external_write_mode():
            log(text)

    for epoch in range(start_epoch, settings.epochs):
        # Cosine schedule over the run's total epochs (computed, so a resumed run may extend it).
        for group in opt.param_groups:
            group["lr"] = float(settings.hyper.lr * 0.5 * (1 + np.cos(np.pi * epoch / settings.epochs)))
        train_loss = _train_epoch(net, opt, loss_fn, images, labels, rng.permutation(tr), settings, device, bar)
        m = {"epoch": epoch + 1, "train_loss": train_loss, "seconds": round(time.perf_counter() - t0, 1),
             "lr": float(opt.param_groups[0]["lr"]),
             "val": binary_metrics(predict(net, images, va, device, settings.precision), labels[va]),
             "test": binary_metrics(predict(net, images, te, device, settings.precision), labels[te])}
        history.append(m)
        say(json.dumps(m))
        append_text(out_dir / "log.jsonl", json.dumps(m) + "\n")
        if m["val"]["accuracy"] > best.get("val", {}).get("accuracy", -1.0):
            best = dict(m)
            meta = {"heldout": best["test"], "validation": best["val"], "epoch": best["epoch"],
                    "train_samples": int(len(tr)), "val_samples": int(len(va)), "test_samples": int(len(te)),
                    "train_positive_fraction": pos_frac, "data": data_summary or {},
                    "split": f"scenes: validation index % {settings.hyper.holdout_every} == 0, "
                             f"test index % {settings.hyper.holdout_every} == {settings.hyper.holdout_every // 2}"}
            save_weights(out_dir / "best_fp16.pt", net, meta)
        # best and history through JSON: plain floats, not numpy scalars, which a data-only
        # (weights_only) load refuses.
        save_atomic({"model": net.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch + 1,
                     "best": json.loads(json.dumps(best)), "history": json.loads(json.dumps(history)),
                     "channels": C, "image_size": S}, out_dir / "last.ckpt")
        if settings.time_limit_s and time.perf_counter() - t0 > settings.time_limit_s:
            say(f"time limit reached after epoch {epoch + 1}")
            break
    bar.close()
    best_path = out_dir / "best_fp16.pt"
    if best_path.exists():
        Path(weights_out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(Path(weights_out), read_bytes_limited(best_path, MAX_TORCH_FILE_BYTES, "scorer weights"))
    report = {"best": best, "heldout": best.get("test"), "epochs_run": len(history), "weights": str(weights_out),
              "train_samples": int(len(tr)), "val_samples": int(len(va)), "test_samples": int(len(te))}
    atomic_write_text(out_dir / "report.json", json.dumps(report, indent=1))
    return report
