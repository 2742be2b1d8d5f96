"""Offline evaluation: grasps judged on the true meshes, and the evaluate command's JSON."""
import json
from pathlib import Path

import numpy as np
import pytest

from mrgpd import io
from mrgpd.cli import main
from mrgpd.config import load_config
from mrgpd.eval.ground_truth import GraspJudge, SurfaceSamples, scene_ground_truth
from mrgpd.eval.offline import average_precision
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


def _grid_face(u, v):
    uu, vv = np.meshgrid(u, v, indexing="ij")
    return uu.ravel(), vv.ravel()


def block_and_wedge() -> SurfaceSamples:
    """Two objects' side faces, 2 mm samples, outward normals, world frame (table z = 0):
    1: a 3 x 4 x 6 cm block at the origin, faces y = +-2 cm (normals +-y);
    2: at x = 0.15 a wedge 6 cm tall whose faces y = +-(3.5 cm - z tan 25 deg) lean in by
       25 degrees (normals (0, +-cos 25, sin 25)), 3 cm long in x."""
    x, z = _grid_face(np.arange(-0.015, 0.01501, 0.002), np.arange(0.0, 0.06001, 0.002))
    tilt = np.radians(25.0)
    pts, nrm, ids = [], [], []
    for sign in (1.0, -1.0):
        pts.append(np.c_[x, np.full(len(x), sign * 0.02), z])
        nrm.append(np.tile([0.0, sign, 0.0], (len(x), 1)))
        ids.append(np.full(len(x), 1))
        pts.append(np.c_[x + 0.15, sign * (0.035 - z * np.tan(tilt)), z])
        nrm.append(np.tile([0.0, sign * np.cos(tilt), np.sin(tilt)], (len(x), 1)))
        ids.append(np.full(len(x), 2))
    return SurfaceSamples(np.concatenate(pts), np.concatenate(nrm), np.concatenate(ids))


def test_grasp_ap_and_top1_on_a_handmade_ranking():
    """GraspNet AP: for each friction coefficient mu in 0.2 .. 1.2 the precision of the top k
    for k = 1..50 (missing grasps are failures), averaged over k, then over mu."""
    cfg = load_config()
    gripper = GripperGeometry.load("panda")
    judge = GraspJudge.of_scene(block_and_wedge(), gripper, cfg)
    # Top-down, closing along y, fingertips at z = 1.5 cm, palm above the 6 cm tops.
    wedge = make_transform(R_DOWN, [0.15, 0.0, 0.04])    # contacts lean 25 deg off the pad: mu >= tan 25 (0.47)
    through_table = make_transform(R_DOWN, [0.0, 0.0, 0.01])  # antipodal on the block, fingertips 1.5 cm under the table
    block = make_transform(R_DOWN, [0.0, 0.0, 0.04])     # flat opposite faces: antipodal at every mu
    air = make_transform(R_DOWN, [0.4, 0.4, 0.1])         # nothing between the fingers
    ranked = GraspSet(np.stack([wedge, through_table, block, air]), np.full(4, 0.08))
    np.testing.assert_array_equal(judge.collision_free(ranked), [True, False, True, True])
    # Default friction cone 20 deg: the 25 deg wedge fails; at 30 deg it holds.
    np.testing.assert_array_equal(judge.success(ranked), [False, False, True, False])
    np.testing.assert_array_equal(judge.success(ranked, friction_deg=30.0), [True, False, True, False])

    k = np.arange(1, 51)
    hits_mu_high = np.zeros(50)
    hits_mu_high[[0, 2]] = 1      # mu 0.6, 0.8, 1.0, 1.2 (atan mu >= 31 deg): the wedge and the block
    hits_mu_low = np.zeros(50)
    hits_mu_low[2] = 1            # mu 0.2, 0.4 (11, 22 deg): the block only
    precision_high = np.mean(np.cumsum(hits_mu_high) / k)   # (1 + 1/2 + 2/3 + sum_{k>=4} 2/k) / 50
    precision_low = np.mean(np.cumsum(hits_mu_low) / k)     # (sum_{k>=3} 1/k) / 50
    expected = (4 * precision_high + 2 * precision_low) / 6
    assert precision_high == pytest.approx((1 + 1 / 2 + 2 / 3 + sum(2 / j for j in range(4, 51))) / 50)
    assert average_precision(judge, ranked) == pytest.approx(expected, rel=1e-12)
    # The block alone: a hit at k = 1 for every mu, the harmonic number H_50 / 50.
    assert average_precision(judge, ranked[2:3]) == pytest.approx(sum(1 / j for j in range(1, 51)) / 50)
    assert average_precision(judge, GraspSet.empty()) == 0.0
    # Top-1 (evaluate's top1_success): the best-ranked grasp alone decides.
    assert not judge.success(ranked[:1])[0] and judge.success(ranked[2:][:1])[0]


def test_evaluate_command_json(tmp_path):
    out = tmp_path / "e.json"
    assert main(["evaluate", str(FIXTURE.parent), "--json", str(out), "--set", "segmentation.kind=oracle",
                 "--set", "scoring.kind=antipodal", "--set", "candidates.num_samples=120"]) == 0
    doc = json.loads(out.read_text())
    assert doc["scenes"] == 1
    seg = doc["segmentation"]
    assert seg["mask_ap50"] == 1.0 and seg["precision"] == 1.0 and seg["recall"] == 1.0  # oracle masks
    # The grasp figures, recomputed here from the same (seeded) pipeline run: top-1 is the best
    # grasp's success on the true meshes, AP the GraspNet formula over the ranked candidates
    # (written out again below), collision-free the share of the chosen grasps.
    from mrgpd.pipeline import GraspPipeline

    cfg = load_config(None, ["segmentation.kind=oracle", "scoring.kind=antipodal", "candidates.num_samples=120"])
    frame = io.read_scene(FIXTURE)
    result = GraspPipeline(cfg).run(frame)
    judge = GraspJudge.of_scene(scene_ground_truth(frame.objects, np.random.default_rng(0)), GripperGeometry.load("panda"), cfg)
    top = result.candidates[:50]
    free = judge.collision_free(top)
    precisions = []
    for mu in (0.2, 0.4, 0.6, 0.8, 1.0, 1.2):
        hits = np.zeros(50)
        hits[:len(top)] = judge.antipodal(top, float(np.degrees(np.arctan(mu)))) & free
        precisions.append(np.mean(np.cumsum(hits) / np.arange(1, 51)))
    g = doc["grasps"]
    assert len(result.grasps) == 4 and len(result.candidates) >= 50
    assert g["top1_success"] == float(judge.success(result.grasps[:1])[0])
    assert g["ap"] == pytest.approx(np.mean(precisions), abs=1e-12) and 0.0 < g["ap"] < 1.0
    assert g["collision_free"] == pytest.approx(judge.collision_free(result.grasps).mean())
    assert g["collision_free_candidates"] == pytest.approx(judge.collision_free(result.candidates).mean())
    assert doc["per_scene"][0]["found"] == 4 and "total" in doc["timing_s"]


def test_evaluate_segmentation_only(tmp_path):
    out = tmp_path / "s.json"
    assert main(["evaluate", str(FIXTURE.parent), "--json", str(out), "--segmentation-only",
                 "--set", "segmentation.kind=oracle"]) == 0
    doc = json.loads(out.read_text())
    assert doc["segmentation"]["mask_ap"] == 1.0 and doc["grasps"]["top1_success"] is None
    # per scene: the labelled instances and how many a mask matched (all of them, for the oracle)
    assert all(s["instances"] == s["matched"] == s["objects"] > 0 for s in doc["per_scene"])
    # several datasets are pooled
    assert main(["evaluate", str(FIXTURE.parent), str(FIXTURE), "--json", str(out), "--segmentation-only",
                 "--set", "segmentation.kind=oracle"]) == 0
    assert json.loads(out.read_text())["scenes"] == 2


def test_hand_contacts_say_what_the_open_hand_goes_into_and_how_deep():
    """Known geometry: a 2 cm cube of instance 7 at the origin on the table. A top-down hand 5 mm
    too low reaches into the table by 5 mm; one whose left finger is centred on the cube's
    face goes into the cube (a finger's depth saturates at half its 1 cm thickness plus the point
    radius, 6.5 mm); one well above touches nothing."""
    from mrgpd.config import Config
    from mrgpd.eval.ground_truth import TABLE_PLANE_WORLD, GraspJudge
    from mrgpd.geometry import make_transform
    from mrgpd.gripper import GripperGeometry

    g = np.arange(-0.01, 0.0101, 0.002)
    cube = np.stack(np.meshgrid(g, g, g + 0.01, indexing="ij"), -1).reshape(-1, 3)
    gripper = GripperGeometry.load("panda")
    judge = GraspJudge(cube, np.tile([0.0, 0.0, 1.0], (len(cube), 1)), gripper, Config(), TABLE_PLANE_WORLD,
                       instance_ids=np.full(len(cube), 7))
    down = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])     # approach -z, closing y
    low = make_transform(down, [0.0, 0.2, gripper.finger_depth / 2 - 0.005])  # fingertips 5 mm under z = 0
    offset = gripper.max_width / 2 + gripper.finger_thickness / 2             # a finger's centre, along y
    into = make_transform(down, [0.0, offset, 0.03])
    above = make_transform(down, [0.0, 0.0, 0.2])
    table, cube_hit, free = judge.hand_contacts(np.stack([low, into, above]))
    assert table["table"] == pytest.approx(0.005, abs=1e-9) and table["points"] == {}
    assert set(cube_hit["points"]) == {7} and cube_hit["table"] == 0.0
    assert cube_hit["points"][7] == pytest.approx(gripper.finger_thickness / 2 + judge.collider.point_radius, abs=2e-3)
    assert free == {"table": 0.0, "points": {}, "index": free["index"]} and len(free["index"]) == 0
    assert list(judge.collision_free(np.stack([low, into, above]))) == [False, False, True]
