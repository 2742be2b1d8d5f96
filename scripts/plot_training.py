#!/usr/bin/env python
"""The learning curve of a `mrgpd train-seg` run, as a PNG: its losses against the step.

    python scripts/plot_training.py runs/seg/log.jsonl --out curve.png [--smooth 5]
        [--point STEP:LABEL=VALUE ...] [--until STEP]

The run's log.jsonl has one record per logged step ("loss" and each loss term); held-out
metrics ("val") are drawn on a second axis when the run had --val. `--point` adds measured
evaluations made outside the run (e.g. `--point 400:real_precision=0.41`), one marker each,
so the curve and the figures that matter sit in one picture. `--until` draws the steps up to
one (e.g. the exported weights') of a run that went on. Needs matplotlib.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

TERMS = ("loss", "loss_classifier", "loss_box_reg", "loss_mask", "loss_objectness", "loss_rpn_box_reg")
#: fields of a "val" record that are counts or times, not rates: not drawn on the 0-1 axis
VAL_COUNTS = ("images", "gt_instances", "pred_instances", "seconds_per_image")


def read_log(path: Path, until: int | None = None) -> tuple[dict, dict]:
    """(term -> [(step, value)], val metric -> [(step, value)]) from a train-seg log.jsonl, the
    steps up to `until` when given."""
    losses: dict = defaultdict(list)
    val: dict = defaultdict(list)
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except ValueError:
            raise ValueError(f"{path} line {n}: not JSON") from None
        step = r.get("step")
        if not isinstance(step, int) or (until is not None and step > until):
            continue
        for k in TERMS:
            if isinstance(r.get(k), (int, float)):
                losses[k].append((step, float(r[k])))
        for k, v in (r.get("val") or {}).items():
            if isinstance(v, (int, float)) and k not in VAL_COUNTS:
                val[k].append((step, float(v)))
    return losses, val


def smoothed(values: list[float], window: int) -> list[float]:
    """Trailing mean over `window` points (the first ones over what there is)."""
    out, acc = [], 0.0
    for i, v in enumerate(values):
        acc += v
        if i >= window:
            acc -= values[i - window]
        out.append(acc / min(i + 1, window))
    return out


def parse_point(text: str) -> tuple[int, str, float]:
    try:
        step, rest = text.split(":", 1)
        label, value = rest.split("=", 1)
        return int(step), label, float(value)
    except ValueError:
        raise ValueError(f"--point {text!r}: expected STEP:LABEL=VALUE") from None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("log", type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--smooth", type=int, default=5, help="trailing-mean window, in logged points")
    ap.add_argument("--point", action="append", default=[], help="STEP:LABEL=VALUE, a measured evaluation")
    ap.add_argument("--title", default=None)
    ap.add_argument("--until", type=int, default=None, help="the last step drawn")
    args = ap.parse_args()
    try:
        losses, val = read_log(args.log, args.until)
        points = [parse_point(p) for p in args.point]
    except (OSError, ValueError) as e:
        print(f"plot_training: {e}", file=sys.stderr)
        return 2
    if not losses:
        print(f"plot_training: {args.log}: no logged losses", file=sys.stderr)
        return 2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    for k in TERMS:
        if losses.get(k):
            steps, values = zip(*losses[k])
            ax.plot(steps, smoothed(list(values), max(1, args.smooth)), label=k, lw=2 if k == "loss" else 1)
    ax.set_xlabel("step")
    ax.set_ylabel(f"training loss (mean of {args.smooth} logged points)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7)
    metrics = dict(val)
    for step, label, value in points:
        metrics.setdefault(label, []).append((step, value))
    if metrics:
        ax2 = ax.twinx()
        styles = [("black", "o"), ("tab:olive", "s"), ("tab:cyan", "^"), ("tab:pink", "D"), ("tab:gray", "v")]
        for i, (k, pts) in enumerate(sorted(metrics.items())):  # colours apart from the losses'
            pts = sorted(pts)
            color, marker = styles[i % len(styles)]
            ax2.plot([s for s, _ in pts], [v for _, v in pts], ls="--", marker=marker, color=color, label=k, ms=6)
        ax2.set_ylim(0, 1)
        ax2.set_ylabel("evaluation")
        ax2.legend(loc="lower left", fontsize=7)
    ax.set_title(args.title or str(args.log.parent.name))
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"plot_training: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
