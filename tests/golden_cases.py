"""Golden outputs: the grasps the default planner chooses and a seeded sim-trials run, recorded
before the issue-15 code moves so that every move can be checked to keep behaviour.

Regenerate (only when a change of behaviour is meant, and say so in the commit):

    PYTHONPATH=$PWD OMP_NUM_THREADS=1 python tests/golden_cases.py [fixture] [judges] [trials]
    PYTHONPATH=$PWD OMP_NUM_THREADS=1 python tests/golden_cases.py recorded [PLANNER [RECORDING]]

The recorded scenes are made again by the tests with the `mrgpd record` commands in RECORDINGS
(seeded, so the same images); only the chosen grasps are stored (tests/golden/).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
FIXTURE = HERE / "fixtures" / "scene_packed"
GOLDEN_GRASPS = HERE / "golden" / "grasps.json"
GOLDEN_TRIALS = HERE / "golden" / "sim_trials.json"
GOLDEN_JUDGES = HERE / "golden" / "judges.json"

# `mrgpd record` arguments of the golden scenes: 25 packed + 25 pile test-split scenes of 5 objects
# (each scene from its own derived seed: the first 6, the goldens before the issue-15 moves, are
# unchanged by the longer recording).
RECORDINGS = {
    "packed": ["--scenes", "25", "--scene-type", "packed", "--objects", "5", "--seed", "15", "--split", "test"],
    "pile": ["--scenes", "25", "--scene-type", "pile", "--objects", "5", "--seed", "15", "--split", "test"],
}
# Planner configurations: the default one (Mask R-CNN), and the oracle segmenter, which runs every
# later stage the same way in seconds rather than minutes on a CPU.
# Both at fp32: runtime.precision's default (auto) is bf16 only on CPUs with native bf16, so a
# golden must name its precision to hold on every machine.
PLANNERS = {"default": ["runtime.precision=fp32"], "oracle": ["segmentation.kind=oracle", "runtime.precision=fp32"]}
# The planners with goldens on the recorded scenes. The default one's Mask R-CNN took minutes a
# scene on the loaded CPU without native bf16 where the goldens were made, so only the shipped
# scene holds it; the oracle runs every later stage the same way.
RECORDED_PLANNERS = ["oracle"]
# The seeded sim-trials run (oracle segmenter; 3 rounds, 10 attempts: 40 s on one worker of the
# 2-core AVX2 machine with a training job on the other core).
TRIALS_ARGS = ["sim-trials", "--scene-type", "packed", "--objects", "3", "--rounds", "3", "--seed", "7",
               "--split", "test", "--workers", "1", "--segmenter", "oracle", "--set", "runtime.precision=fp32"]
# Attempt keys that hold wall-clock times: not compared.
POSE_ATOL, SCORE_ATOL = 1e-6, 1e-4


def record_scenes(root: Path, recordings=tuple(RECORDINGS)) -> list[Path]:
    """The golden scenes, written under `root` by `mrgpd record`; returns the scene folders."""
    from mrgpd.cli import main

    paths = []
    for name in recordings:
        out = root / name
        assert main(["record", "--out", str(out), *RECORDINGS[name]]) == 0
        paths += sorted(out.glob("scene_*"))
    return paths


def recorded_golden_path(planner_name: str, recording: str) -> Path:
    return HERE / "golden" / f"grasps_{planner_name}_{recording}.json"


def scene_key(path: Path) -> str:
    return f"{path.parent.name}/{path.name}"


def planner(name: str):
    from mrgpd.config import load_config
    from mrgpd.pipeline import GraspPipeline

    return GraspPipeline(load_config(None, ["runtime.threads=1", *PLANNERS[name]]))


def chosen_grasps(pipeline, scene: Path) -> dict:
    """What the planner chose on one recorded scene: its best grasp per target, best first."""
    from mrgpd import io

    r = pipeline.run(io.read_scene(scene))
    g = r.grasps
    return {"instance_ids": [int(i) for i in g.instance_ids], "poses": np.round(g.poses, 9).tolist(),
            "widths": np.round(g.widths, 9).tolist(), "scores": np.round(g.scores, 7).tolist(),
            "depth_tolerant": [bool(t) for t in r.grasps_depth_tolerant],
            "num_candidates": len(r.candidates)}


def assert_same_grasps(got: dict, want: dict, where: str) -> None:
    assert got["instance_ids"] == want["instance_ids"], f"{where}: instance ids {got['instance_ids']}"
    assert got["depth_tolerant"] == want["depth_tolerant"], f"{where}: depth-tolerant flags"
    assert got["num_candidates"] == want["num_candidates"], f"{where}: candidate count"
    np.testing.assert_allclose(got["poses"], want["poses"], rtol=0, atol=POSE_ATOL, err_msg=f"{where}: poses")
    np.testing.assert_allclose(got["widths"], want["widths"], rtol=0, atol=POSE_ATOL, err_msg=f"{where}: widths")
    np.testing.assert_allclose(got["scores"], want["scores"], rtol=0, atol=SCORE_ATOL, err_msg=f"{where}: scores")


def run_trials(out_dir: Path) -> list[dict]:
    """The seeded sim-trials run's attempts, without their wall-clock times."""
    from mrgpd.cli import main

    out = out_dir / "t.json"
    assert main([*TRIALS_ARGS, "--json", str(out), "--set", "runtime.threads=1"]) == 0
    lines = (out_dir / "t.attempts.jsonl").read_text().splitlines()
    from mrgpd.eval.trials import without_wall_clock

    return [without_wall_clock(json.loads(x)) for x in lines]


def assert_same_attempts(got: list[dict], want: list[dict]) -> None:
    assert len(got) == len(want), f"{len(got)} attempts, golden has {len(want)}"
    for i, (a, b) in enumerate(zip(got, want)):
        assert sorted(a) == sorted(b), f"attempt {i}: keys {sorted(set(a) ^ set(b))}"
        for k in b:
            if isinstance(b[k], float) or (isinstance(b[k], list) and b[k] and isinstance(b[k][0], float)):
                np.testing.assert_allclose(a[k], b[k], rtol=0, atol=SCORE_ATOL if k == "score" else POSE_ATOL,
                                           err_msg=f"attempt {i}: {k}")
            else:
                assert a[k] == b[k], f"attempt {i}: {k} = {a[k]!r}, golden {b[k]!r}"


# The ground-truth judges (offline evaluation, bench --gt, grasp-label data) on fixed inputs.
JUDGE_PLANNER = ["runtime.threads=1", "segmentation.kind=oracle", "scoring.kind=antipodal",
                 "candidates.num_samples=200"]
GRASP_DATA = {"overrides": ["runtime.threads=1", "camera.randomize_view=true"], "samples_per_object": 40,
              "seed": 3, "index": 0, "per_class": 10, "max_candidates": 120, "execute_per_class": 1}


def _bits(mask) -> str:
    return "".join("1" if b else "0" for b in np.asarray(mask, bool))


def judge_outputs(tmp: Path) -> dict:
    """What each ground-truth judge says about fixed grasps: the oracle planner's candidates on the
    shipped scene (evaluate's judge and bench's --gt judge on the same true surfaces), and the
    labels of one grasp-data scene."""
    import hashlib

    from mrgpd import io
    from mrgpd.config import load_config
    from mrgpd.eval.ground_truth import GraspJudge, scene_ground_truth
    from mrgpd.eval.offline import average_precision
    from mrgpd.pipeline import GraspPipeline

    cfg = load_config(None, JUDGE_PLANNER)
    pipeline = GraspPipeline(cfg)
    frame = io.read_scene(FIXTURE)
    cands = pipeline.run(frame).candidates
    truth = scene_ground_truth(frame.objects, np.random.default_rng(0))
    judge = GraspJudge.of_scene(truth, pipeline.gripper, cfg)
    out = {"candidates": len(cands),
           "offline": {"success": _bits(judge.success(cands)), "collision_free": _bits(judge.collision_free(cands)),
                       "ap": round(average_precision(judge, cands), 9)}}
    from mrgpd.eval.grasp_stage import judge_on_truth

    # The true surfaces as a --gt cloud file (float32, as the bench reads it).
    gt_points, _, gt_normals = io.read_cloud(io.write_cloud(tmp / "truth.pcd", truth.points, normals=truth.normals))
    out["bench"] = {k: (round(v, 9) if isinstance(v, float) else v)
                    for k, v in judge_on_truth(cands, gt_points, gt_normals, pipeline.gripper, cfg, 1).items()}
    from mrgpd.graspdata import scene_samples
    g = GRASP_DATA
    s = scene_samples(load_config(None, g["overrides"]), g["seed"], g["index"], g["per_class"],
                      g["max_candidates"], g["execute_per_class"], g["samples_per_object"])
    out["grasp_data"] = {"candidates": s.candidates, "positives": s.positives, "labels": _bits(s.labels),
                         "labels_true": _bits(s.labels_true), "left": s.left.tolist(), "right": s.right.tolist(),
                         "widths": np.round(s.widths, 9).tolist(), "depth_scale": round(s.depth_scale, 9),
                         "images_sha256": hashlib.sha256(np.ascontiguousarray(s.images).tobytes()).hexdigest(),
                         "physical": s.physical}
    return out


def _write(path: Path, doc) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1 if path in (GOLDEN_TRIALS, GOLDEN_JUDGES) else 0) + "\n")


def main(parts: list[str]) -> None:
    import tempfile

    doc = json.loads(GOLDEN_GRASPS.read_text()) if GOLDEN_GRASPS.exists() and "fixture" in parts else {}
    doc["recordings"] = {k: "mrgpd record --out OUT " + " ".join(v) for k, v in RECORDINGS.items()}
    doc["planners"] = {k: " ".join(f"--set {s}" for s in v) for k, v in PLANNERS.items()}
    planners = {name: planner(name) for name in PLANNERS}
    if "fixture" in parts:
        doc.pop("recorded", None)
        doc["fixture"] = {name: chosen_grasps(p, FIXTURE) for name, p in planners.items()}
        _write(GOLDEN_GRASPS, doc)
    if parts and parts[0] == "recorded":  # recorded [PLANNER [RECORDING]]
        names = parts[1:2] or RECORDED_PLANNERS
        recordings = parts[2:3] or list(RECORDINGS)
        with tempfile.TemporaryDirectory() as tmp:
            for rec in recordings:
                scenes = record_scenes(Path(tmp), [rec])
                for name in names:
                    out = {"recording": doc["recordings"][rec], "planner": doc["planners"][name], "scenes": {}}
                    for s in scenes:  # written after each scene: a partial file is still of use
                        out["scenes"][scene_key(s)] = chosen_grasps(planners[name], s)
                        _write(recorded_golden_path(name, rec), out)
                        print(name, scene_key(s), flush=True)
        return
    if "judges" in parts:
        with tempfile.TemporaryDirectory() as tmp:
            _write(GOLDEN_JUDGES, judge_outputs(Path(tmp)))
    if "trials" in parts:
        with tempfile.TemporaryDirectory() as tmp:
            attempts = run_trials(Path(tmp))
        _write(GOLDEN_TRIALS, {"command": "mrgpd " + " ".join(TRIALS_ARGS) + " --json OUT --set runtime.threads=1",
                               "attempts": attempts})


if __name__ == "__main__":
    sys.path.insert(0, str(HERE.parent))
    main(sys.argv[1:] or ["fixture", "judges", "trials"])
