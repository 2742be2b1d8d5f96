"""`mrgpd report R.json [R2.json ...] --out report.html`: sim-trials and evaluate results as one HTML page."""
from __future__ import annotations

import sys
from pathlib import Path

from .common import sidecar_path


def add_arguments(p) -> None:
    p.add_argument("results", nargs="+", type=Path,
                   help="sim-trials --json files (their .attempts.jsonl beside them) and/or evaluate --json files")
    p.add_argument("--out", required=True, type=Path, help="the HTML file; its PNGs go beside it")
    p.add_argument("--title", default="mrgpd report")


def run(args, cfg) -> int:
    from ..eval.report import write_report

    written = write_report(args.results, args.out, lambda p: sidecar_path(p, ".attempts.jsonl"), args.title)
    print(f"report: {written[0]}" + (f" and {len(written) - 1} PNGs beside it" if len(written) > 1 else ""),
          file=sys.stderr)
    return 0
