"""The clutter-removal loop: a seed fixes the attempts, worker processes do not change them,
and the summary's rates are the attempts' counts."""
import json

import pytest

from mrgpd.cli import main
from mrgpd.eval.trials import without_wall_clock

from test_scripts_small import run_script  # the script run in this process

FAST = ["--segmenter", "oracle", "--set", "scoring.kind=antipodal", "--set", "candidates.num_samples=40",
        "--set", "runtime.threads=2"]


def run_trials(tmp_path, name, objects, seed, workers):
    out = tmp_path / f"{name}.json"
    assert main(["sim-trials", "--scene-type", "packed", "--objects", str(objects), "--rounds", "2",
                 "--seed", str(seed), "--workers", str(workers), "--json", str(out), "--split", "test"] + FAST) == 0
    attempts = [json.loads(x) for x in (tmp_path / f"{name}.attempts.jsonl").read_text().splitlines()]
    return json.loads(out.read_text()), attempts


def measured(summary_key):
    """Summary keys that are wall-clock measurements (times, throughput), never equal between runs."""
    return "time" in summary_key or "per_minute" in summary_key


def without_timing(attempts):
    return [without_wall_clock(r) for r in attempts]  # wall-clock, the only fields allowed to differ


def check_rates_are_the_counts(summary, attempts):
    """success = successes / attempts and declutter = objects cleared / objects placed, counted
    here from the attempt records (one record per grasp executed; `no_grasp` ends a round)."""
    executed = [r for r in attempts if r["reason"] != "no_grasp"]
    successes = sum(r["success"] for r in executed)
    assert (summary["attempts"], summary["successes"]) == (len(executed), successes)
    assert summary["success_rate"] == pytest.approx(successes / len(executed))
    placed = {r["round"]: r["objects_placed"] for r in attempts}
    # Each success removes its object, and in these seeded rounds nothing else leaves the table,
    # so the objects cleared are the successes (the round's own count agrees).
    per_round = {i: sum(r["success"] for r in executed if r["round"] == i) for i in placed}
    for r in attempts:
        assert r["objects_cleared_in_round"] == per_round[r["round"]]
    assert summary["objects_total"] == sum(placed.values())
    assert summary["declutter_rate"] == pytest.approx(sum(per_round.values()) / sum(placed.values()))
    assert sum(summary["outcomes"].values()) == len(attempts)
    # An attempt follows the one before: the objects left drop by one after each success.
    for a, b in zip(attempts, attempts[1:]):
        if a["round"] == b["round"]:
            assert b["attempt"] == a["attempt"] + 1
            assert b["objects_left"] == a["objects_left"] - int(a["success"])


def test_two_rounds_same_attempts_with_one_and_two_worker_processes(tmp_path):
    """Seed 11, one object per round: each round succeeds at its first attempt (2 attempts, 2
    successes; before the scale-robust choice round 0 slipped once first).
    The two-worker run goes through the process pool (spawned workers, each its own pipeline)."""
    one, a1 = run_trials(tmp_path, "w1", objects=1, seed=11, workers=1)
    two, a2 = run_trials(tmp_path, "w2", objects=1, seed=11, workers=2)
    assert [r["round"] for r in a1] == [0, 1]
    assert [r["reason"] for r in a1] == ["success", "success"]
    assert without_timing(a1) == without_timing(a2)
    assert {k: v for k, v in one.items() if not measured(k)} == {k: v for k, v in two.items() if not measured(k)}
    check_rates_are_the_counts(one, a1)
    assert one["success_rate"] == 1.0 and one["declutter_rate"] == 1.0
    check_the_records_and_the_report(one, a1, tmp_path / "w1.json")


def check_the_records_and_the_report(doc, records, path):
    """The summary records the config that ran; each attempt what a failure is read from; the
    README's reading of a run (scripts/trials_report.py) prints its row and depth-noise breakdown."""
    for key in ("rounds", "attempts", "successes", "objects_total", "objects_cleared", "success_rate",
                "declutter_rate", "planning_time_s", "config"):
        assert key in doc
    assert doc["rounds"] == 2 and doc["objects_total"] == 2 and doc["attempts"] >= 1
    sim = doc["config"]["sim"]  # the recorded config is the one that ran, not the defaults
    assert (sim["scene_type"], sim["objects"], sim["split"]) == ("packed", 1, "test")
    for r in records:
        assert 0.8 < r["depth_noise_scale"] < 1.2
        if r["reason"] == "no_grasp":
            assert len(r["labels_left"]) == r["objects_left"]
        else:
            assert len(r["quaternion_xyzw"]) == 4 and isinstance(r["touched"], list)
            assert isinstance(r["depth_tolerant"], bool) and len(r["camera_position"]) == 3
            assert r["reason"] == "collision_pregrasp" or r["approach_short_m"] is not None
    # One worker's throughput is the records' own attempt times (render, plan, execute), each
    # longer than its planning.
    assert all(r["attempt_time_s"] > r["planning_time_s"] > 0 for r in records)
    assert doc["attempts_per_minute_per_worker"] == pytest.approx(
        60 * len(records) / sum(r["attempt_time_s"] for r in records))
    done = run_script("trials_report.py", path)
    assert done.returncode == 0 and "success by depth-noise scale" in done.stdout, done.stderr
    assert "attempts/min per worker" in done.stdout
    tried = [r for r in records if r["reason"] != "no_grasp"]
    if tried:   # each tried target's true class, with its successes over its attempts
        line = next(x for x in done.stdout.splitlines() if "success by the target's true class" in x)
        assert all(r["target_label"] == r["label"] for r in tried if r["success"])
        label = tried[0]["target_label"]
        ok = sum(r["success"] for r in tried if r["target_label"] == label)
        assert f"{label} {ok}/{sum(r['target_label'] == label for r in tried)}" in line


@pytest.mark.slow
def test_a_seeded_run_repeats_and_workers_do_not_matter_with_two_objects(tmp_path):
    first, a1 = run_trials(tmp_path, "a", objects=2, seed=5, workers=1)
    again, a2 = run_trials(tmp_path, "b", objects=2, seed=5, workers=1)
    pooled, a3 = run_trials(tmp_path, "c", objects=2, seed=5, workers=2)
    assert len(a1) >= 4 and without_timing(a1) == without_timing(a2) == without_timing(a3)
    check_rates_are_the_counts(first, a1)
    other, a4 = run_trials(tmp_path, "d", objects=2, seed=6, workers=1)
    assert without_timing(a4) != without_timing(a1)   # the seed is what fixes them
