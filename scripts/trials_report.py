"""Read `mrgpd sim-trials` results: one summary row per run and its success by depth-noise scale.

    .venv/bin/python scripts/trials_report.py r_packed.json r_pile.json [...]

For each `--json` file (and the `.attempts.jsonl` beside it) it prints the README's row
(success rate with its 95 % Wilson interval, declutter rate = successes / objects placed as
GIGA's, the objects knocked out of the workspace as a count apart, planned class lifted,
planning median, outcomes), each base seed's rates and their mean +- sample sd when the run
had several (`sim-trials --seeds`), and the
success of the attempts binned by `depth_noise_scale`, the simulated camera's whole-image
depth factor for the view planned on (the planner never sees it), the success of the chosen
grasps that passed the depth-tolerance check and of those that did not, how many grasps went
to unexplained clusters (label "object"), the success and failure causes by the target's true
class, and the objects left when a round ended on "nothing found".
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from mrgpd.commands.common import sidecar_path  # noqa: E402 (the repository on the path first)
from mrgpd.eval.report import wilson_interval  # noqa: E402
from mrgpd.eval.trials import declutter_rate  # noqa: E402

SCALE_BINS = [(0.0, 0.97), (0.97, 0.99), (0.99, 1.01), (1.01, 1.03), (1.03, float("inf"))]


def report(path: Path) -> list[str]:
    doc = json.loads(path.read_text())
    attempts_path = sidecar_path(path, ".attempts.jsonl")
    attempts = [json.loads(line) for line in attempts_path.read_text().splitlines() if line.strip()]
    tried = [a for a in attempts if a["reason"] != "no_grasp"]
    on_class = sum(1 for a in tried if a["success"] and a["label"] == a["planned_label"])
    successes, total = doc["successes"], doc["objects_total"]
    # Files written before the knocked-out count: every object cleared but not lifted was knocked out.
    knocked = doc.get("objects_knocked_out", doc["objects_cleared"] - successes)
    lines = [f"{path.name}: success {doc['success_rate']:.3f} ({successes}/{doc['attempts']}, 95% "
             f"{_interval(successes, doc['attempts'])}), declutter {successes / total if total else 0.0:.3f} "
             f"({successes}/{total}), knocked out {knocked}, "
             f"planned class lifted {on_class}/{doc['attempts']}, planning median "
             f"{doc['planning_time_s']['median']:.2f} s, {_rate(doc.get('attempts_per_minute_per_worker'))}, "
             f"outcomes {doc['outcomes']}"]
    seeds = sorted({a["base_seed"] for a in attempts if a.get("base_seed") is not None})
    if len(seeds) > 1:
        rates = []
        for seed in seeds:
            mine = [a for a in attempts if a.get("base_seed") == seed]
            real = [a for a in mine if a["reason"] != "no_grasp"]
            ok = sum(a["success"] for a in real)
            rates.append((ok / len(real) if real else 0.0, declutter_rate(mine)))
            lines.append(f"  seed {seed}: success {rates[-1][0]:.3f} ({ok}/{len(real)}, 95% "
                         f"{_interval(ok, len(real))}), declutter {rates[-1][1]:.3f}")
        v = np.array(rates)
        lines.append(f"  over {len(seeds)} seeds (mean +- sd): success {v[:, 0].mean():.3f} +- "
                     f"{v[:, 0].std(ddof=1):.3f}, declutter {v[:, 1].mean():.3f} +- {v[:, 1].std(ddof=1):.3f}")
    if tried and "depth_noise_scale" in tried[0]:
        cells = []
        for lo, hi in SCALE_BINS:
            group = [a for a in tried if lo <= a["depth_noise_scale"] < hi]
            ok = sum(a["success"] for a in group)
            rate = f"{ok / len(group):.2f}" if group else "-"
            cells.append(f"[{lo:.2f}, {hi:.2f}): {rate} ({ok}/{len(group)})")
        lines.append("  success by depth-noise scale: " + "  ".join(cells))
    if tried and "depth_tolerant" in tried[0]:
        parts = []
        for name, flag in (("depth-tolerant", True), ("not tolerant", False)):
            group = [a for a in tried if a["depth_tolerant"] == flag]
            ok = sum(a["success"] for a in group)
            parts.append(f"{name} {len(group)}, success {ok / len(group):.2f}" if group else f"{name} 0")
        unexplained = [a for a in tried if a["planned_label"] == "object"]
        parts.append(f"aimed at unexplained clusters {len(unexplained)}, "
                     f"success {sum(a['success'] for a in unexplained)}")
        lines.append("  chosen grasps: " + "; ".join(parts))
    by_class = collections.defaultdict(list)
    for a in tried:   # the object lifted, or else gone for (files before target_label: the lifted one's)
        by_class[a.get("target_label", a["label"]) or "(none)"].append(a)
    if tried:
        cells = []
        for label in sorted(by_class):
            group = by_class[label]
            fails = collections.Counter(a["reason"] for a in group if not a["success"])
            why = f" [{', '.join(f'{r} {n}' for r, n in fails.most_common())}]" if fails else ""
            cells.append(f"{label} {sum(a['success'] for a in group)}/{len(group)}{why}")
        lines.append("  success by the target's true class: " + "; ".join(cells))
    left = collections.Counter(label for a in attempts if a["reason"] == "no_grasp"
                               for label in a.get("labels_left", []))
    if left:
        lines.append(f"  left when nothing was found: {dict(left)}")
    return lines


def _interval(k: int, n: int) -> str:
    ci = wilson_interval(k, n)
    return "-" if ci is None else f"{ci[0]:.3f}-{ci[1]:.3f}"


def _rate(per_minute) -> str:
    """One worker's attempts a minute, or that the file does not say (written before the field)."""
    return "attempts/min per worker -" if per_minute is None else f"{per_minute:.1f} attempts/min per worker"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", type=Path, help="sim-trials --json files")
    args = ap.parse_args()
    for path in args.results:
        if not path.exists() or path.suffix != ".json":
            print(f"{path}: expected an existing sim-trials .json file", file=sys.stderr)
            return 2
        try:
            print("\n".join(report(path)))
        except (OSError, KeyError, json.JSONDecodeError) as e:
            print(f"{path}: not a sim-trials result ({e})", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
