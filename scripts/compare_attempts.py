#!/usr/bin/env python
"""Are two sim-trials attempts files the same run? Byte-for-byte after sorting by (round, attempt).

    python scripts/compare_attempts.py A.attempts.jsonl B.attempts.jsonl [--keep-times]

Each line is re-serialised with sorted keys and the lines are sorted by (round, attempt), so
the order in which workers finished does not count. The wall-clock fields
(`planning_time_s`, `stage_times_s`, `attempt_time_s`) are measured, never equal between two runs, and are
dropped unless --keep-times. Prints the verdict and the first differing record; exit 0 when
equal, 1 when not, 2 on a bad file.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mrgpd.eval.trials import without_wall_clock  # noqa: E402


def canonical_lines(path: str, keep_times: bool) -> list[str]:
    """The records of `path` as sorted-key JSON lines, sorted by (round, attempt)."""
    rows = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                r = json.loads(line)
            except ValueError as e:
                raise ValueError(f"{path} line {n}: not JSON ({e})") from None
            if not isinstance(r, dict) or "round" not in r:
                raise ValueError(f"{path} line {n}: not an attempt record (no 'round')")
            if not keep_times:
                r = without_wall_clock(r)
            rows.append(r)
    rows.sort(key=lambda r: (r["round"], -1 if r.get("attempt") is None else r["attempt"]))
    return [json.dumps(r, sort_keys=True) for r in rows]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--keep-times", action="store_true", help="compare the wall-clock fields too")
    args = ap.parse_args()
    try:
        a, b = canonical_lines(args.a, args.keep_times), canonical_lines(args.b, args.keep_times)
    except (OSError, ValueError) as e:
        print(f"compare_attempts: {e}", file=sys.stderr)
        return 2
    rounds = len({json.loads(x)["round"] for x in a})
    if a == b:
        print(f"equal: {len(a)} records, {rounds} rounds")
        return 0
    for i, (x, y) in enumerate(zip(a, b)):
        if x != y:
            print(f"differ at record {i}:\n  {args.a}: {x}\n  {args.b}: {y}")
            return 1
    print(f"differ: {len(a)} records in {args.a}, {len(b)} in {args.b}")
    return 1


if __name__ == "__main__":
    sys.exit(main())
