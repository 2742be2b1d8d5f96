"""`mrgpd report`: rates and Wilson intervals from a handmade attempts file, checked by hand."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest

from mrgpd.cli import main
from mrgpd.eval.report import Rate, round_rows, run_name, trial_stats, wilson_interval


def _rec(rnd, k, placed, success, reason, label, scale, t, cleared):
    return {"round": rnd, "attempt": k, "objects_placed": placed, "success": success, "reason": reason,
            "planned_label": label, "depth_noise_scale": scale, "planning_time_s": t,
            "objects_cleared_in_round": cleared, "stage_times_s": {}}


# Round 0: 3 objects, 2 grasped, then nothing found with one left (cleared 2).
# Round 1: 4 objects, 1 grasped, 1 knocked out, two failures in a row end it (cleared 2).
ATTEMPTS = [
    _rec(0, 0, 3, True, "success", "mug", 0.98, 1.0, 2),
    _rec(0, 1, 3, False, "slipped", "bowl", 1.00, 2.0, 2),
    _rec(0, 2, 3, True, "success", "bowl", 1.00, 3.0, 2),
    _rec(0, 3, 3, False, "no_grasp", "", 1.00, 0.5, 2),
    _rec(1, 0, 4, True, "success", "mug", 1.02, 1.5, 2),
    _rec(1, 1, 4, False, "collision", "mug", 0.96, 2.5, 2),
    _rec(1, 2, 4, False, "slipped", "bowl", 1.05, 1.0, 2),
]


def test_wilson_interval_against_hand_values():
    # Worked by hand with z = 1.96: centre (p + z^2/2n) / (1 + z^2/n),
    # half-width z / (1 + z^2/n) * sqrt(p(1-p)/n + z^2/4n^2).
    assert wilson_interval(8, 10) == pytest.approx((0.4902, 0.9433), abs=2e-4)
    assert wilson_interval(3, 6) == pytest.approx((0.1876, 0.8124), abs=2e-4)
    assert wilson_interval(3, 7) == pytest.approx((0.1582, 0.7495), abs=2e-4)
    # k = 0: the lower end is 0, the upper z^2 / (n + z^2) = 3.8415 / 13.8415.
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=2e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=2e-4)
    assert wilson_interval(0, 0) is None
    with pytest.raises(ValueError):
        wilson_interval(4, 3)


def test_trial_stats_from_handmade_attempts():
    s = trial_stats(ATTEMPTS, "r")
    assert s.rounds == 2
    assert (s.success.k, s.success.n) == (3, 6)          # no_grasp is not an attempt
    assert (s.declutter.k, s.declutter.n) == (3, 7)      # successes over objects placed, not (placed - left)
    assert s.declutter.interval == pytest.approx((0.1582, 0.7495), abs=2e-4)
    assert s.knocked_out == 1
    assert s.failures == {"collision": 1, "no_grasp": 1, "slipped": 2}
    assert {c: (r.k, r.n) for c, r in s.by_class.items()} == {"bowl": (1, 3), "mug": (2, 3)}
    assert [(b, r.k, r.n) for b, r in s.by_depth_scale] == [
        ("[0.00, 0.97)", 0, 1), ("[0.97, 0.99)", 1, 1), ("[0.99, 1.01)", 1, 2), ("[1.01, 1.03)", 1, 1),
        (">= 1.03", 0, 1)]
    assert float(np.median(s.planning_times_s)) == 1.5  # every planner call, no_grasp included
    assert Rate(3, 6).text() == "0.500 [0.188, 0.812] (3/6)"


def _write_run(folder, name, attempts, **summary):
    (folder / f"{name}.json").write_text(json.dumps({"rounds": 2, "attempts": 6, "success_rate": 0.5,
                                                     "outcomes": {}, "scene_type": "pile", **summary}))
    (folder / f"{name}.attempts.jsonl").write_text("".join(json.dumps(r) + "\n" for r in attempts))
    return folder / f"{name}.json"


def test_report_cli_writes_self_contained_html(tmp_path, capsys):
    a = _write_run(tmp_path, "run_a", ATTEMPTS)
    b = _write_run(tmp_path, "run_b", [dict(r, success=True, reason="success") if r["reason"] == "slipped" else r
                                       for r in ATTEMPTS])
    out = tmp_path / "rep" / "report.html"
    assert main(["report", str(a), str(b), "--out", str(out)]) == 0
    page = out.read_text()
    assert "0.500 [0.188, 0.812] (3/6)" in page             # run_a success
    assert "0.429 [0.158, 0.750] (3/7)" in page             # run_a declutter
    assert "0.833 [0.436, 0.970] (5/6)" in page             # run_b success, side by side
    assert "run_a" in page and "run_b" in page
    assert "http://" not in page and "https://" not in page  # nothing fetched from the network
    import matplotlib  # noqa: F401  (the dev extra installs it)
    pngs = sorted(p.name for p in out.parent.glob("report_*.png"))
    assert pngs == ["report_by_class.png", "report_by_depth_scale.png", "report_failures.png",
                    "report_planning_time.png", "report_rates.png"]
    assert all((out.parent / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    assert page.count('src="data:image/png;base64,') == len(pngs)


def test_report_of_an_evaluate_result(tmp_path):
    doc = {"scenes": 2, "segmentation": {"mask_ap": 0.5, "pr_curve": {"iou": 0.5, "recall": [0.0, 0.5, 1.0],
                                                                      "classes": {"precision": [1.0, 0.8, -1]},
                                                                      "agnostic": None}},
           "grasps": {"top1_success": 0.5, "ap": 0.3, "ap_by_friction": {"0.2": 0.1, "1.2": 0.5}}}
    (tmp_path / "ev.json").write_text(json.dumps(doc))
    out = tmp_path / "ev.html"
    assert main(["report", str(tmp_path / "ev.json"), "--out", str(out)]) == 0
    page = out.read_text()
    assert "grasp AP at friction 1.2" in page and "0.500" in page
    import matplotlib  # noqa: F401  (the dev extra installs it)
    assert (tmp_path / "ev_seg_pr.png").exists() and (tmp_path / "ev_grasp_ap_mu.png").exists()


@pytest.mark.parametrize("damage, message", [
    (lambda d: (d / "run_a.attempts.jsonl").unlink(), "attempts file not found"),
    (lambda d: (d / "run_a.attempts.jsonl").write_text('{"round": 0}\n'), "run_a.attempts.jsonl:1: not an attempts"),
    (lambda d: (d / "run_a.attempts.jsonl").write_text("[1, 2\n"), "run_a.attempts.jsonl:1: not JSON"),
    (lambda d: (d / "run_a.json").write_text("{}"), "not a sim-trials or evaluate result"),
])
def test_report_bad_input_is_a_one_line_error(tmp_path, capsys, damage, message):
    a = _write_run(tmp_path, "run_a", ATTEMPTS)
    damage(tmp_path)
    assert main(["report", str(a), "--out", str(tmp_path / "r.html")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert not (tmp_path / "r.html").exists()


def test_evaluate_writes_pr_curve_ap_by_friction_and_report(tmp_path):
    from pathlib import Path

    fixture = Path(__file__).parent / "fixtures" / "scene_packed"
    out, page = tmp_path / "e.json", tmp_path / "e.html"
    assert main(["evaluate", str(fixture.parent), "--json", str(out), "--report", str(page),
                 "--set", "segmentation.kind=oracle", "--set", "scoring.kind=antipodal",
                 "--set", "candidates.num_samples=120"]) == 0
    doc = json.loads(out.read_text())
    curve = doc["segmentation"]["pr_curve"]
    assert len(curve["recall"]) == 101 and curve["recall"][-1] == 1.0
    assert curve["classes"]["precision"] == [1.0] * 101      # oracle masks: precision 1 at every recall
    by_mu = doc["grasps"]["ap_by_friction"]
    assert list(by_mu) == ["0.2", "0.4", "0.6", "0.8", "1.0", "1.2"]
    assert np.mean(list(by_mu.values())) == pytest.approx(doc["grasps"]["ap"])
    aps = list(by_mu.values())
    assert all(a <= b + 1e-12 for a, b in zip(aps, aps[1:]))  # a wider friction cone passes more grasps
    assert "grasp AP at friction 0.2" in page.read_text()


def test_runs_of_one_name_from_two_folders_get_their_folder_names(tmp_path):
    (tmp_path / "packed").mkdir()
    (tmp_path / "pile").mkdir()
    a = _write_run(tmp_path / "packed", "r", ATTEMPTS)
    b = _write_run(tmp_path / "pile", "r", ATTEMPTS[:4])
    assert main(["report", str(a), str(b), "--out", str(tmp_path / "r.html")]) == 0
    page = (tmp_path / "r.html").read_text()
    # Both ran the same (pile, 2 rounds): their names get their files.
    assert "<th>pile, 2 rounds (packed/r.json)</th><th>pile, 2 rounds (pile/r.json)</th>" in page
    assert "0.667 [0.208, 0.939] (2/3)" in page  # pile/r: round 0 alone, 2 of 3 grasps


def _rounds_tables(page: str) -> list[str]:
    return re.findall(r"<h3>Rounds: .*?</table>", page, flags=re.S)


def test_round_rows_from_handmade_attempts():
    rows = round_rows(ATTEMPTS)
    assert [r.key for r in rows] == [(None, 0), (None, 1)]
    assert [(r.placed, r.executed, r.successes, r.cleared) for r in rows] == [(3, 3, 2, 2), (4, 3, 1, 2)]
    assert [o[2] for o in rows[0].outcomes] == ["success", "slipped", "success", "no_grasp"]
    assert [r.ended for r in rows] == ["no grasp found", "2 failures in a row"]
    cleared = round_rows([dict(r, objects_cleared_in_round=3) for r in ATTEMPTS[:3]])
    assert cleared[0].ended == "table cleared"


def test_report_has_a_table_and_strip_per_round(tmp_path):
    a = _write_run(tmp_path, "run_a", ATTEMPTS)
    out = tmp_path / "r.html"
    assert main(["report", str(a), "--out", str(out)]) == 0
    page = out.read_text()
    (table,) = _rounds_tables(page)
    rows = re.findall(r"<tr>(.*?)</tr>", table)
    assert len(rows) == 1 + 2                                 # the header and one row per round
    cells = [re.findall(r"<td[^>]*>(.*?)</td>", r) for r in rows[1:]]
    assert [c[:6] for c in cells] == [["0", "3", "3", "2", "2", "-"], ["1", "4", "3", "1", "2", "-"]]
    # The strip: one mark per record, in order, the cause on hover; then the causes and the end.
    assert re.findall(r'class="s (\w+)"', cells[0][6]) == ["ok", "fail", "ok", "none"]
    assert re.findall(r'class="s (\w+)"', cells[1][6]) == ["ok", "fail", "fail"]
    assert 'title="attempt 1: slipped (bowl)"' in cells[0][6]
    assert cells[0][7:] == ["1: slipped; 3: no_grasp", "no grasp found"]
    assert cells[1][7:] == ["1: collision; 2: slipped", "2 failures in a row"]
    assert "no-failures" not in page


def test_report_says_no_failures_and_draws_no_empty_axis(tmp_path):
    clean = [dict(r, success=True, reason="success") for r in ATTEMPTS if r["reason"] != "no_grasp"]
    a = _write_run(tmp_path, "run_a", clean)  # its summary counts 6 attempts, as the records
    out = tmp_path / "r.html"
    assert main(["report", str(a), "--out", str(out)]) == 0
    page = out.read_text()
    assert 'class="no-failures">No failures' in page and "<td>failures</td><td>none</td>" in page
    assert not (tmp_path / "r_failures.png").exists() and 'alt="failures"' not in page
    assert (tmp_path / "r_rates.png").exists()               # the other figures are still drawn
    (table,) = _rounds_tables(page)
    assert table.count("<tr>") == 3 and 'class="s fail"' not in table and 'class="s none"' not in table


def test_run_name_from_its_parameters(tmp_path):
    a = _write_run(tmp_path, "run_a", ATTEMPTS, seed=7, protocol="giga", config={"sim": {"objects": 5}})
    (tmp_path / "run_a.params.json").write_text(json.dumps({"objects": 5, "scene_type": "pile", "seed": 7}))
    b = _write_run(tmp_path, "run_b", ATTEMPTS, scene_type="packed")   # objects from its params file only
    (tmp_path / "run_b.params.json").write_text(json.dumps({"objects": 4, "seed": [0, 1], "scene_type": "x"}))
    out = tmp_path / "r.html"
    assert main(["report", str(a), str(b), "--out", str(out)]) == 0
    page = out.read_text()
    assert "<th>pile, 5 objects, 2 rounds, seed 7, protocol giga</th>" in page
    assert "<th>packed, 4 objects, 2 rounds, seeds 0,1</th>" in page     # the summary wins over params
    assert "<td>result file</td><td>run_a.json</td><td>run_b.json</td>" in page
    assert "<h3>Rounds: pile, 5 objects, 2 rounds, seed 7, protocol giga</h3>" in page
    assert run_name({}) == ""
    # A run that says nothing of what ran keeps its file's name.
    (tmp_path / "bare").mkdir()
    (tmp_path / "bare" / "x.json").write_text(json.dumps({"outcomes": {}, "success_rate": 0.0}))
    (tmp_path / "bare" / "x.attempts.jsonl").write_text(json.dumps(ATTEMPTS[0]) + "\n")
    assert main(["report", str(tmp_path / "bare" / "x.json"), "--out", str(out)]) == 0
    assert "<th>x</th>" in out.read_text()


def test_text_from_files_is_escaped_and_nothing_is_fetched(tmp_path):
    evil = "<script>alert(1)</script>"
    records = [dict(r, reason=evil if r["reason"] == "slipped" else r["reason"], planned_label=evil)
               for r in ATTEMPTS]
    a = _write_run(tmp_path, "run_a", records, scene_type=evil, segmenter=evil, protocol=evil)
    (tmp_path / "run_a.params.json").write_text(json.dumps({"objects": evil}))
    out = tmp_path / "r.html"
    assert main(["report", str(a), "--out", str(out)]) == 0
    page = out.read_text()
    assert "<script" not in page and "alert(1)</" not in page
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert f'title="attempt 1: &lt;script&gt;alert(1)&lt;/script&gt; (&lt;script&gt;' in page
    # No network resource: every src/href is a data: URI or a fragment.
    links = re.findall(r"""(?:src|href)\s*=\s*["']?([^"'\s>]*)""", page, flags=re.I)
    assert links and all(x.startswith("data:") or x.startswith("#") for x in links)
    assert not re.search(r"https?://", page) and "@import" not in page and "url(" not in page
