"""Behaviour kept: the chosen grasps and a seeded sim-trials run match the golden outputs
in tests/golden/ (made by tests/golden_cases.py; poses to 1e-6, scores to 1e-4)."""
import json

import pytest

import golden_cases as gc


@pytest.fixture(scope="module")
def golden():
    return json.loads(gc.GOLDEN_GRASPS.read_text())


def test_oracle_planner_chooses_the_golden_grasps_on_the_shipped_scene(golden):
    got = gc.chosen_grasps(gc.planner("oracle"), gc.FIXTURE)
    gc.assert_same_grasps(got, golden["fixture"]["oracle"], "scene_packed (oracle)")


@pytest.mark.slow
def test_default_planner_chooses_the_golden_grasps_on_the_shipped_scene(golden):
    got = gc.chosen_grasps(gc.planner("default"), gc.FIXTURE)
    gc.assert_same_grasps(got, golden["fixture"]["default"], "scene_packed (default)")


@pytest.mark.slow
@pytest.mark.parametrize("recording", list(gc.RECORDINGS))
@pytest.mark.parametrize("name", gc.RECORDED_PLANNERS)
def test_planner_chooses_the_golden_grasps_on_recorded_scenes(tmp_path, name, recording):
    want = json.loads(gc.recorded_golden_path(name, recording).read_text())["scenes"]
    scenes = {gc.scene_key(s): s for s in gc.record_scenes(tmp_path, [recording])}
    assert set(want) <= set(scenes) and len(want) >= 3
    p = gc.planner(name)
    for key in sorted(want):
        gc.assert_same_grasps(gc.chosen_grasps(p, scenes[key]), want[key], f"{key} ({name})")


@pytest.mark.slow
def test_seeded_sim_trials_give_the_golden_attempts(tmp_path):
    want = json.loads(gc.GOLDEN_TRIALS.read_text())["attempts"]
    gc.assert_same_attempts(gc.run_trials(tmp_path), want)


@pytest.mark.slow
def test_ground_truth_judges_give_the_golden_verdicts(tmp_path):
    want = json.loads(gc.GOLDEN_JUDGES.read_text())
    got = gc.judge_outputs(tmp_path)
    assert got == want
