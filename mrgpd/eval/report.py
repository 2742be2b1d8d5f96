"""Reports a person reads: sim-trials and evaluate results as one self-contained HTML page.

    write_report([Path("r_packed.json"), Path("r_pile.json")], Path("report.html"))

A sim-trials run is read from its summary JSON (scene type, split, segmenter: what ran) and
its attempts side file (`OUT.attempts.jsonl`); every rate is computed from the attempts
records, never taken from the summary:

- success rate = successful grasps / grasps executed (records whose reason is not
  "no_grasp"), with a 95% Wilson interval over the grasps;
- declutter rate = successful grasps / objects placed, pooled over rounds (GIGA's
  definition), with a 95% Wilson interval over the objects; objects that left the table
  without being grasped ("knocked out") are counted separately and not as cleared;
- failures by reason (or a "no failures" note), success by the planned class (`planned_label`)
  and by the view's depth-noise scale (`depth_noise_scale`), and a histogram of the planning
  times of every planner call (no_grasp calls included);
- one row per round: objects placed, grasps executed and succeeded, objects cleared and knocked
  out, a strip of its attempts' outcomes in order, the causes of its failures, and why it ended.

A run is named by what ran (scene type, objects, rounds, seed, protocol: from its summary JSON
and the `OUT.params.json` beside it), with its file name added only where two runs share one.
Every text taken from a file is HTML-escaped.

An evaluate result gives its segmentation precision-recall curves (IoU 0.5, COCO's 101
recall points) and its grasp AP by friction coefficient, where the JSON holds them.

Figures are drawn with matplotlib's Agg backend (`pip install -e '.[report]'`) and written
as PNGs beside the HTML, which embeds them as base64 data URIs (no network, one file to
send). Without matplotlib the page holds the tables alone and says so.
"""
from __future__ import annotations

import base64
import collections
import html
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import InputError
from ..io import atomic_write_bytes, read_bytes_limited, read_json

Z_95 = 1.959963984540054      # the standard normal's 0.975 quantile
DEPTH_SCALE_BINS = [(0.0, 0.97), (0.97, 0.99), (0.99, 1.01), (1.01, 1.03), (1.03, math.inf)]
_ATTEMPT_KEYS = ("round", "success", "reason", "objects_placed", "planning_time_s")


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float] | None:
    """The Wilson score interval (lo, hi) of a binomial proportion; None when trials == 0."""
    if trials <= 0:
        return None
    if not 0 <= successes <= trials:
        raise ValueError(f"{successes} successes out of {trials} trials")
    p, n, z2 = successes / trials, trials, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass
class Rate:
    """k out of n, its proportion and 95% Wilson interval (None where n == 0)."""
    k: int
    n: int

    @property
    def value(self) -> float | None:
        return self.k / self.n if self.n else None

    @property
    def interval(self) -> tuple[float, float] | None:
        return wilson_interval(self.k, self.n)

    def text(self) -> str:
        if not self.n:
            return "- (0/0)"
        lo, hi = self.interval
        return f"{self.value:.3f} [{lo:.3f}, {hi:.3f}] ({self.k}/{self.n})"

    def to_dict(self) -> dict:
        return {"k": self.k, "n": self.n, "rate": self.value,
                "ci95": list(self.interval) if self.n else None}


@dataclass
class RoundRow:
    """One round of a run, from its attempts records in order."""
    key: tuple                       # (base seed or None, round index)
    placed: int
    outcomes: list[tuple[int, bool, str, str]]   # (attempt, success, reason, planned label) per record
    cleared: int | None              # objects that left the table by any means, where recorded
    knocked_out: int | None
    ended: str                       # why the round stopped

    @property
    def executed(self) -> int:
        return sum(1 for _, _, reason, _ in self.outcomes if reason != "no_grasp")

    @property
    def successes(self) -> int:
        return sum(1 for _, ok, _, _ in self.outcomes if ok)


def round_rows(attempts: list[dict], max_consecutive_failures: int = 2) -> list[RoundRow]:
    """One RoundRow per (base seed, round) in the attempts records, in the order they first appear."""
    groups: dict[tuple, list[dict]] = {}
    for r in attempts:
        groups.setdefault((r.get("base_seed"), r["round"]), []).append(r)
    rows = []
    for key, recs in groups.items():
        placed, last = int(recs[-1]["objects_placed"]), recs[-1]
        cleared = int(last["objects_cleared_in_round"]) if "objects_cleared_in_round" in last else None
        knocked = int(last["objects_knocked_out_in_round"]) if "objects_knocked_out_in_round" in last else None
        trailing = 0
        for r in reversed(recs):  # failures in a row at the end of the round
            if r["success"] or r["reason"] == "no_grasp":
                break
            trailing += 1
        executed = sum(1 for r in recs if r["reason"] != "no_grasp")
        if last["reason"] == "no_grasp":
            ended = "no grasp found"
        elif cleared is not None and cleared >= placed:
            ended = "table cleared"
        elif trailing >= max_consecutive_failures:
            ended = f"{trailing} failures in a row"
        elif executed >= 3 * placed:
            ended = "attempt limit (3 per object)"
        else:
            ended = "-"
        rows.append(RoundRow(key=key, placed=placed, cleared=cleared, knocked_out=knocked, ended=ended,
                             outcomes=[(int(r.get("attempt", k)), bool(r["success"]), str(r["reason"]),
                                        str(r.get("planned_label") or "")) for k, r in enumerate(recs)]))
    return rows


@dataclass
class TrialStats:
    """What the report shows of one sim-trials run, all from its attempts records."""
    name: str
    meta: dict
    rounds: int
    success: Rate
    declutter: Rate
    knocked_out: int | None          # objects that left the table without a successful grasp
    failures: dict[str, int]         # reason -> count, over unsuccessful records (no_grasp included)
    by_class: dict[str, Rate]
    by_depth_scale: list[tuple[str, Rate]]
    planning_times_s: np.ndarray
    notes: list[str] = field(default_factory=list)
    rounds_detail: list[RoundRow] = field(default_factory=list)
    source: str = ""                 # the result file it was read from, as the report names it

    def to_dict(self) -> dict:
        t = self.planning_times_s
        return {"name": self.name, "rounds": self.rounds, "success": self.success.to_dict(),
                "declutter": self.declutter.to_dict(), "knocked_out": self.knocked_out,
                "failures": self.failures, "by_class": {k: r.to_dict() for k, r in self.by_class.items()},
                "by_depth_scale": {b: r.to_dict() for b, r in self.by_depth_scale},
                "planning_time_s": {"median": float(np.median(t)) if len(t) else None,
                                    "p95": float(np.percentile(t, 95)) if len(t) else None},
                "notes": self.notes}


def _bin_name(lo: float, hi: float) -> str:
    return f"[{lo:.2f}, {hi:.2f})" if math.isfinite(hi) else f">= {lo:.2f}"


def trial_stats(attempts: list[dict], name: str = "", meta: dict | None = None) -> TrialStats:
    """The report's figures of one run from its attempts records (the attempts JSONL lines)."""
    meta = dict(meta or {})
    placed: dict[int, int] = {}
    cleared: dict[int, int] = {}
    round_successes: collections.Counter = collections.Counter()
    for r in attempts:
        placed[r["round"]] = int(r["objects_placed"])
        if "objects_cleared_in_round" in r:
            cleared[r["round"]] = int(r["objects_cleared_in_round"])
        round_successes[r["round"]] += bool(r["success"])
    executed = [r for r in attempts if r["reason"] != "no_grasp"]
    successes = sum(1 for r in executed if r["success"])
    objects = sum(placed.values())
    knocked = (sum(cleared[i] - round_successes[i] for i in cleared) if len(cleared) == len(placed) and placed
               else None)
    failures = collections.Counter(r["reason"] for r in attempts if not r["success"])
    by_class: dict[str, list[int]] = {}
    for r in executed:
        c = by_class.setdefault(r.get("planned_label") or "(unlabelled)", [0, 0])
        c[0] += bool(r["success"])
        c[1] += 1
    by_scale = []
    if any("depth_noise_scale" in r for r in executed):
        for lo, hi in DEPTH_SCALE_BINS:
            group = [r for r in executed if lo <= float(r.get("depth_noise_scale", math.nan)) < hi]
            by_scale.append((_bin_name(lo, hi), Rate(sum(bool(r["success"]) for r in group), len(group))))
    rounds = int(meta.get("rounds", len(placed)))
    mcf = meta.get("max_consecutive_failures", 2)
    notes = []
    if rounds != len(placed):
        notes.append(f"the summary names {rounds} rounds, the attempts file holds records of {len(placed)}")
    if "attempts" in meta and meta["attempts"] != len(executed):
        notes.append(f"the summary counts {meta['attempts']} attempts, the attempts file {len(executed)}")
    return TrialStats(name=name, meta=meta, rounds=rounds, success=Rate(successes, len(executed)),
                      declutter=Rate(successes, objects), knocked_out=knocked, failures=dict(sorted(failures.items())),
                      by_class={k: Rate(*v) for k, v in sorted(by_class.items())}, by_depth_scale=by_scale,
                      planning_times_s=np.array([float(r["planning_time_s"]) for r in attempts], dtype=np.float64),
                      notes=notes, rounds_detail=round_rows(attempts, int(mcf) if isinstance(mcf, int) else 2))


# ---- reading ----------------------------------------------------------------------------
MAX_ATTEMPTS_BYTES = 1 << 30  # bytes of an attempts file read back by --resume (a few KB an attempt)


def _read_json(path: Path) -> dict:
    doc = read_json(path)  # a bounded regular file: a FIFO, a device or a huge integer is a one-line error
    if not isinstance(doc, dict):
        raise InputError(f"{path}: not a sim-trials or evaluate result (a JSON object is expected)")
    return doc


def read_attempts(path: Path) -> list[dict]:
    """The attempts JSONL records; each must be an object holding the keys the report uses."""
    if not path.is_file():
        raise InputError(f"{path}: attempts file not found (sim-trials writes it beside its --json)")
    try:
        text = read_bytes_limited(path, MAX_ATTEMPTS_BYTES, "attempts file").decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a UTF-8 text file") from None
    records = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError as e:
            raise InputError(f"{path}:{lineno}: not JSON ({e.msg})") from None
        except ValueError:  # an integer over Python's int-string limit
            raise InputError(f"{path}:{lineno}: a JSON integer too long to read") from None
        missing = [k for k in _ATTEMPT_KEYS if not isinstance(r, dict) or k not in r]
        if missing:
            raise InputError(f"{path}:{lineno}: not an attempts record (missing {', '.join(missing)})")
        records.append(r)
    return records


def result_kind(doc: dict) -> str:
    if "outcomes" in doc and "success_rate" in doc:
        return "sim-trials"
    if "segmentation" in doc and "grasps" in doc:
        return "evaluate"
    raise InputError("not a sim-trials or evaluate result (neither 'outcomes' nor 'segmentation' is there)")


def run_name(meta: dict) -> str:
    """A run's name from what ran, e.g. "pile, 3 objects, 2 rounds, seed 0, protocol mrgpd"; "" where
    the summary says none of it (then the file name stands in)."""
    parts = []
    if meta.get("scene_type") is not None:
        parts.append(str(meta["scene_type"]))
    for key, unit in (("objects", "objects"), ("rounds", "rounds")):
        if meta.get(key) is not None:
            parts.append(f"{meta[key]} {unit}")
    seed = meta.get("seed")
    if isinstance(seed, list):
        parts.append("seeds " + ",".join(str(x) for x in seed))
    elif seed is not None:
        parts.append(f"seed {seed}")
    if meta.get("protocol") is not None:
        parts.append(f"protocol {meta['protocol']}")
    return ", ".join(parts)


def params_path(path: Path) -> Path:
    """The parameters file sim-trials writes beside its --json: r.json -> r.params.json."""
    p = Path(path)
    return p.with_name((p.stem if p.suffix == ".json" else p.name) + ".params.json")


def load_trials(path: Path, attempts_file: Path, doc: dict | None = None, name: str | None = None) -> TrialStats:
    """A sim-trials run from its summary JSON `path`, its attempts JSONL `attempts_file` and, where
    it is there, its parameters file beside it (`params_path`: objects, max_consecutive_failures).
    `name`: the run's name; by default from its parameters (`run_name`), else the file stem."""
    doc = _read_json(path) if doc is None else doc
    meta = {k: doc[k] for k in ("rounds", "attempts", "scene_type", "split", "seed", "segmenter", "screening",
                                "protocol") if k in doc}
    config = doc.get("config") if isinstance(doc.get("config"), dict) else {}
    sim = config.get("sim") if isinstance(config.get("sim"), dict) else {}
    notes, params = [], {}
    pp = params_path(path)
    if pp.is_file():
        try:
            params = read_json(pp)  # bounded, a regular file only
        except InputError as e:  # the report still stands on the summary and the attempts
            notes.append(f"parameters not read ({e})")
    params = params if isinstance(params, dict) else {}
    for k, value in (("objects", sim.get("objects")), ("protocol", sim.get("protocol"))):
        if meta.get(k) is None and value is not None:
            meta[k] = value
    for k in ("objects", "scene_type", "seed", "split", "max_consecutive_failures"):
        if meta.get(k) is None and params.get(k) is not None:
            meta[k] = params[k]
    stats = trial_stats(read_attempts(attempts_file), name or run_name(meta) or path.stem, meta)
    stats.notes[:0] = notes
    stats.source = path.name
    return stats


# ---- figures ----------------------------------------------------------------------------
def _pyplot():
    try:  # lazy: matplotlib is optional (the report extra)
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt  # lazy: as above

    return plt


def _errbars(rates: list[Rate]) -> tuple[np.ndarray, np.ndarray]:
    vals = np.array([r.value if r.n else np.nan for r in rates], dtype=float)
    err = np.zeros((2, len(rates)))
    for i, r in enumerate(rates):
        if r.n:
            lo, hi = r.interval
            err[:, i] = (r.value - lo, hi - r.value)
    return vals, err


def _grouped_bars(ax, groups: list[str], series: dict[str, list[Rate]]) -> None:
    width = 0.8 / max(1, len(series))
    x = np.arange(len(groups))
    for j, (label, rates) in enumerate(series.items()):
        vals, err = _errbars(rates)
        ax.bar(x + (j - (len(series) - 1) / 2) * width, np.nan_to_num(vals), width, yerr=err, capsize=3,
               label=label)
    ax.set_xticks(x, groups, rotation=30 if len(groups) > 4 else 0, ha="right" if len(groups) > 4 else "center")
    ax.set_ylim(0, 1.05)
    ax.grid(axis="y", alpha=0.3)
    if len(series) > 1:
        ax.legend(fontsize=8)


def trial_figures(runs: list[TrialStats], plt) -> dict[str, object]:
    """{name: matplotlib Figure} for the sim-trials section."""
    names = [r.name for r in runs]
    figs = {}
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    _grouped_bars(ax, names, {"success": [r.success for r in runs], "declutter": [r.declutter for r in runs]})
    ax.set_ylabel("rate (95% Wilson interval)")
    ax.set_title("success and declutter rates")
    figs["rates"] = fig

    reasons = sorted({k for r in runs for k in r.failures})
    if reasons:  # none: the page says "no failures" (an empty axis says nothing)
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        x, width = np.arange(len(reasons)), 0.8 / max(1, len(runs))
        for j, r in enumerate(runs):
            ax.bar(x + (j - (len(runs) - 1) / 2) * width, [r.failures.get(k, 0) for k in reasons], width,
                   label=r.name)
        ax.set_xticks(x, reasons, rotation=30, ha="right")
        ax.set_ylabel("records")
        ax.set_title("failures by reason")
        if len(runs) > 1:
            ax.legend(fontsize=8)
        figs["failures"] = fig

    classes = sorted({k for r in runs for k in r.by_class})
    if classes:
        fig, ax = plt.subplots(figsize=(max(6.4, 0.6 * len(classes) * max(1, len(runs))), 3.6))
        _grouped_bars(ax, classes, {r.name: [r.by_class.get(c, Rate(0, 0)) for c in classes] for r in runs})
        ax.set_ylabel("success rate")
        ax.set_title("success by planned class")
        figs["by_class"] = fig

    with_scale = [r for r in runs if r.by_depth_scale]
    if with_scale:
        bins = [b for b, _ in with_scale[0].by_depth_scale]
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        _grouped_bars(ax, bins, {r.name: [rate for _, rate in r.by_depth_scale] for r in with_scale})
        ax.set_xlabel("depth-noise scale of the view planned on")
        ax.set_ylabel("success rate")
        ax.set_title("success by depth-noise scale")
        figs["by_depth_scale"] = fig

    times = [r.planning_times_s for r in runs if len(r.planning_times_s)]
    if times:
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        edges = np.histogram_bin_edges(np.concatenate(times), bins=30)
        for r in runs:
            if len(r.planning_times_s):
                ax.hist(r.planning_times_s, bins=edges, histtype="step", linewidth=1.5, label=r.name)
        ax.set_xlabel("planning time per planner call (s)")
        ax.set_ylabel("calls")
        ax.set_title("planning time")
        if len(runs) > 1:
            ax.legend(fontsize=8)
        figs["planning_time"] = fig
    return figs


def evaluate_figures(docs: list[tuple[str, dict]], plt) -> dict[str, object]:
    """{name: Figure}: segmentation PR curves and grasp AP by friction coefficient, where held."""
    figs = {}
    curves = [(n, d["segmentation"].get("pr_curve")) for n, d in docs if d.get("segmentation", {}).get("pr_curve")]
    if curves:
        fig, ax = plt.subplots(figsize=(5.2, 4.2))
        for n, c in curves:
            for kind, style in (("classes", "-"), ("agnostic", "--")):
                if c.get(kind):
                    pr = np.array(c[kind]["precision"], dtype=float)
                    ax.plot(c["recall"], np.where(pr < 0, np.nan, pr), style, label=f"{n} ({kind})")
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.05)
        ax.set_title(f"segmentation precision-recall (mask IoU {curves[0][1].get('iou', 0.5)})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        figs["seg_pr"] = fig
    by_mu = [(n, d["grasps"]["ap_by_friction"]) for n, d in docs if d.get("grasps", {}).get("ap_by_friction")]
    if by_mu:
        fig, ax = plt.subplots(figsize=(5.2, 3.6))
        for n, m in by_mu:
            mus = sorted(m, key=float)
            ax.plot([float(u) for u in mus], [m[u] for u in mus], "o-", label=n)
        ax.set_xlabel("friction coefficient")
        ax.set_ylabel("grasp AP (top-50)")
        ax.set_ylim(0, 1.05)
        ax.set_title("grasp AP by friction coefficient")
        ax.grid(alpha=0.3)
        if len(by_mu) > 1:
            ax.legend(fontsize=8)
        figs["grasp_ap_mu"] = fig
    return figs


# ---- HTML -------------------------------------------------------------------------------
_CSS = ("body{font-family:sans-serif;margin:2em;max-width:70em}table{border-collapse:collapse;margin:1em 0}"
        "td,th{border:1px solid #bbb;padding:.3em .6em;text-align:right}th{background:#eee}"
        "td:first-child,th:first-child{text-align:left}img{max-width:100%;margin:.5em 0}.note{color:#a40}"
        "td.l{text-align:left}.s{display:inline-block;min-width:1.3em;text-align:center;color:#fff;"
        "border-radius:2px;margin-right:2px;font-size:90%}.ok{background:#2a8a3a}.fail{background:#c23b2b}"
        ".none{background:#888}")


class _Html(str):
    """A table cell that is already HTML (built here, its file-borne text escaped): not escaped again."""


def _table(header: list[str], rows: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in header)
    body = "".join("<tr>" + "".join(f'<td class="l">{c}</td>' if isinstance(c, _Html)
                                    else f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>"
                   for row in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def _strip(row: RoundRow) -> _Html:
    """The round's attempts in order, one small box each: a tick (success), a cross (failure), a
    dash (no grasp found); the hover text says the attempt, its outcome and the planned class."""
    cells = []
    for k, ok, reason, label in row.outcomes:
        kind, mark = ("ok", "&#10003;") if ok else ("none", "&ndash;") if reason == "no_grasp" else ("fail", "&#10007;")
        tip = f"attempt {k}: {reason}" + (f" ({label})" if label else "")
        cells.append(f'<span class="s {kind}" title="{html.escape(tip)}">{mark}</span>')
    return _Html("".join(cells))


def rounds_table(run: TrialStats) -> str:
    """The per-round table of one run (`RoundRow`s): its rows, then what the strip's marks mean."""
    seeds = len({k[0] for k in (r.key for r in run.rounds_detail)}) > 1
    header = (["seed"] if seeds else []) + ["round", "objects placed", "grasps executed", "successes",
                                           "cleared", "knocked out", "attempts in order", "failures (attempt: cause)",
                                           "round ended"]
    rows = []
    for r in run.rounds_detail:
        causes = "; ".join(f"{k}: {reason}" for k, ok, reason, _ in r.outcomes if not ok) or "none"
        rows.append(([r.key[0]] if seeds else []) + [
            r.key[1], r.placed, r.executed, r.successes, "-" if r.cleared is None else r.cleared,
            "-" if r.knocked_out is None else r.knocked_out, _strip(r), causes, r.ended])
    return (f"<h3>Rounds: {html.escape(run.name)}</h3>" + _table(header, rows)
            + '<p>Attempts: <span class="s ok">&#10003;</span> success, <span class="s fail">&#10007;</span> '
              'failure, <span class="s none">&ndash;</span> no grasp found (not an attempt); hover for the '
              "cause and the planned class.</p>")


def _fmt(x, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def trials_section(runs: list[TrialStats]) -> str:
    rows = []
    for label, get in (
            ("scene type", lambda r: r.meta.get("scene_type", "-")), ("split", lambda r: r.meta.get("split", "-")),
            ("segmenter", lambda r: r.meta.get("segmenter", "-")),
            ("screening", lambda r: r.meta.get("screening", "-")), ("seed", lambda r: r.meta.get("seed", "-")),
            ("rounds", lambda r: r.rounds), ("success rate [95% CI] (k/n)", lambda r: r.success.text()),
            ("declutter rate [95% CI] (k/n)", lambda r: r.declutter.text()),
            ("objects knocked out (not cleared)", lambda r: "-" if r.knocked_out is None else r.knocked_out),
            ("planning time median (s)", lambda r: _fmt(np.median(r.planning_times_s) if len(r.planning_times_s)
                                                        else None, 2)),
            ("planning time p95 (s)", lambda r: _fmt(np.percentile(r.planning_times_s, 95)
                                                     if len(r.planning_times_s) else None, 2))):
        rows.append([label] + [get(r) for r in runs])
    reasons = sorted({k for r in runs for k in r.failures})
    rows += [[f"failures: {k}"] + [r.failures.get(k, 0) for r in runs] for k in reasons]
    rows.insert(0, ["result file"] + [r.source or "-" for r in runs])
    if not reasons:
        rows.append(["failures"] + ["none"] * len(runs))
    parts = ["<h2>Clutter-removal trials</h2>",
             "<p>Success rate = successful grasps / grasps executed. Declutter rate = successful grasps / "
             "objects placed, pooled over rounds (GIGA's definition; objects knocked off the table without a "
             "grasp are counted separately, not as cleared). Intervals are 95% Wilson score intervals. All "
             "figures are computed from each run's attempts records.</p>",
             _table(["run"] + [r.name for r in runs], rows)]
    if not reasons:
        parts.append('<p class="no-failures">No failures: every grasp executed succeeded and no view lacked a '
                     "grasp, so there is no failures-by-reason figure.</p>")
    classes = sorted({k for r in runs for k in r.by_class})
    if classes:
        parts += ["<h3>Success by planned class</h3>",
                  _table(["class"] + [r.name for r in runs],
                         [[c] + [r.by_class.get(c, Rate(0, 0)).text() for r in runs] for c in classes])]
    with_scale = [r for r in runs if r.by_depth_scale]
    if with_scale:
        bins = [b for b, _ in with_scale[0].by_depth_scale]
        parts += ["<h3>Success by depth-noise scale of the view planned on</h3>",
                  _table(["scale"] + [r.name for r in with_scale],
                         [[b] + [dict(r.by_depth_scale)[b].text() for r in with_scale] for b in bins])]
    for r in runs:
        parts += [f'<p class="note">{html.escape(r.name)}: {html.escape(n)}</p>' for n in r.notes]
    parts += [rounds_table(r) for r in runs if r.rounds_detail]
    return "\n".join(parts)


def evaluate_section(docs: list[tuple[str, dict]]) -> str:
    keys = [("scenes", lambda d: d.get("scenes")),
            ("mask AP", lambda d: d["segmentation"].get("mask_ap")),
            ("mask AP50", lambda d: d["segmentation"].get("mask_ap50")),
            ("precision @ IoU 0.5", lambda d: d["segmentation"].get("precision")),
            ("recall @ IoU 0.5", lambda d: d["segmentation"].get("recall")),
            ("class-agnostic mask AP", lambda d: d["segmentation"].get("agnostic_mask_ap")),
            ("grasp top-1 success", lambda d: d["grasps"].get("top1_success")),
            ("grasp AP", lambda d: d["grasps"].get("ap")),
            ("chosen grasps collision-free", lambda d: d["grasps"].get("collision_free"))]
    rows = [[k] + [_fmt(v) if isinstance(v, float) or v is None else str(v) for v in (get(d) for _, d in docs)]
            for k, get in keys]
    mus = sorted({m for _, d in docs for m in d["grasps"].get("ap_by_friction") or {}}, key=float)
    rows += [[f"grasp AP at friction {m}"] + [_fmt((d["grasps"].get("ap_by_friction") or {}).get(m))
                                              for _, d in docs] for m in mus]
    parts = ["<h2>Offline evaluation</h2>", _table(["result"] + [n for n, _ in docs], rows)]
    for n, d in docs:
        missing = [w for w, ok in (("segmentation pr_curve", d["segmentation"].get("pr_curve")),
                                   ("grasps ap_by_friction", d["grasps"].get("ap_by_friction"))) if not ok]
        if missing:
            parts.append(f'<p class="note">{html.escape(n)}: no {", no ".join(missing)} in this result '
                         f"(written by an older evaluate, or nothing to measure)</p>")
    return "\n".join(parts)


def _png_bytes(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight", metadata={"Software": None})
    return buf.getvalue()


def write_report(paths: list[Path], out: Path, attempts_of: Callable[[Path], Path],
                 title: str = "mrgpd report") -> list[Path]:
    """The HTML page `out` and its PNGs (`<out stem>_<figure>.png` beside it) of sim-trials and/or
    evaluate result files; `attempts_of(json_path)` names a sim-trials run's attempts JSONL.
    Returns the files written."""
    if not paths:
        raise InputError("report: give at least one result .json")
    trials: list[TrialStats] = []
    evals: list[tuple[str, dict]] = []
    stems = [Path(p).stem for p in paths]
    unique = len(set(stems)) == len(stems)  # else r.json from two folders: named folder/r
    for p in paths:
        p = Path(p)
        stem = p.stem if unique else f"{p.parent.name}/{p.stem}"
        doc = _read_json(p)
        try:
            kind = result_kind(doc)
        except InputError as e:
            raise InputError(f"{p}: {e}") from None
        if kind == "sim-trials":
            run = load_trials(p, attempts_of(p), doc)
            run.source = p.name if unique else f"{p.parent.name}/{p.name}"
            trials.append(run)
        else:
            evals.append((stem, doc))
    # Runs are named by what ran; two that ran the same (or say nothing of it) get their files added.
    names = collections.Counter(r.name for r in trials)
    for r in trials:
        if names[r.name] > 1:
            r.name = f"{r.name} ({r.source})"
    out = Path(out)
    if out.is_dir():
        raise InputError(f"--out {out}: is a folder; give the HTML file to write")
    out.parent.mkdir(parents=True, exist_ok=True)
    plt = _pyplot()
    sections, figures = [], {}
    if trials:
        sections.append(trials_section(trials))
        if plt:
            figures.update(trial_figures(trials, plt))
    if evals:
        sections.append(evaluate_section(evals))
        if plt:
            figures.update(evaluate_figures(evals, plt))

    written, imgs = [], []
    for name, fig in figures.items():
        png = _png_bytes(fig)
        plt.close(fig)
        path = out.with_name(f"{out.stem}_{name}.png")
        atomic_write_bytes(path, png)
        written.append(path)
        imgs.append(f'<img alt="{name}" src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}">')
    note = ("" if plt else '<p class="note">matplotlib is not installed (pip install -e \'.[report]\'), '
            "so this page has tables only.</p>")
    page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>"
            f"<p>Sources: {html.escape(', '.join(Path(p).name for p in paths))}</p>{note}"
            + "\n".join(sections) + "<h2>Figures</h2>" * bool(imgs) + "\n".join(imgs) + "</body></html>")
    atomic_write_bytes(out, page.encode("utf-8"))
    return [out] + written
