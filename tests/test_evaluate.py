"""Offline evaluation: grasps judged on the true meshes, and the evaluate command's JSON."""
import json
from pathlib import Path

import numpy as np

from mrgpd import io
from mrgpd.cli import main
from mrgpd.config import load_config
from mrgpd.eval.ground_truth import GraspJudge, scene_ground_truth
from mrgpd.geometry import make_transform
from mrgpd.gripper import GripperGeometry
from mrgpd.types import GraspSet

FIXTURE = Path(__file__).parent / "fixtures" / "scene_packed"
R_DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])  # approach -z, close along y


def test_judge_on_true_geometry():
    frame = io.read_scene(FIXTURE)
    cfg = load_config()
    gripper = GripperGeometry.load("panda")
    judge = GraspJudge.of_scene(scene_ground_truth(frame.objects, np.random.default_rng(0)), gripper, cfg)
    bottle = next(o for o in frame.objects if o.label == "bottle")
    top = bottle.T_world_object[:3, 3].copy()
    pts = judge.points[np.linalg.norm(judge.points[:, :2] - top[:2], axis=1) < 0.05]
    z_top = pts[:, 2].max()
    grasps = GraspSet(np.stack([
        make_transform(R_DOWN, [top[0], top[1], z_top - 0.02]),     # down over the bottle's neck
        make_transform(R_DOWN, [top[0], top[1], -0.01]),             # through the table
        make_transform(R_DOWN, [0.5, 0.5, 0.1]),                     # empty air, far away
    ]), [0.04, 0.04, 0.04])
    free = judge.collision_free(grasps)
    assert free[0] and not free[1] and free[2]
    ok = judge.success(grasps)
    assert not ok[1] and not ok[2]
    # A closing direction that happens to be antipodal on a round neck whichever way it turns.
    assert ok[0]


def test_evaluate_command_json(tmp_path):
    out = tmp_path / "e.json"
    assert main(["evaluate", str(FIXTURE.parent), "--json", str(out), "--set", "segmentation.kind=oracle",
                 "--set", "scoring.kind=antipodal", "--set", "candidates.num_samples=120"]) == 0
    doc = json.loads(out.read_text())
    assert doc["scenes"] == 1
    seg = doc["segmentation"]
    assert seg["mask_ap50"] == 1.0 and seg["precision"] == 1.0 and seg["recall"] == 1.0  # oracle masks
    g = doc["grasps"]
    for k in ("top1_success", "ap", "collision_free"):
        assert 0.0 <= g[k] <= 1.0
    assert "total" in doc["timing_s"]


def test_evaluate_segmentation_only(tmp_path):
    out = tmp_path / "s.json"
    assert main(["evaluate", str(FIXTURE.parent), "--json", str(out), "--segmentation-only",
                 "--set", "segmentation.kind=oracle"]) == 0
    doc = json.loads(out.read_text())
    assert doc["segmentation"]["mask_ap"] == 1.0 and doc["grasps"]["top1_success"] is None
    # several datasets are pooled
    assert main(["evaluate", str(FIXTURE.parent), str(FIXTURE), "--json", str(out), "--segmentation-only",
                 "--set", "segmentation.kind=oracle"]) == 0
    assert json.loads(out.read_text())["scenes"] == 2
