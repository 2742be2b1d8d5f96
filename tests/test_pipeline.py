"""The joined pipeline on a shipped scene, the detect command and the sim-trials loop."""
import json
from pathlib import Path

import numpy as np
import pytest

from mrgpd import io
from mrgpd.cli import main
from mrgpd.candidates import CandidateSampler
from mrgpd.config import load_config, with_values
from mrgpd.gripper import GripperGeometry
from mrgpd.pipeline import GraspPipeline, GraspPlanner
from mrgpd.screening import GraspSelector

FIXTURE = Path(__file__).parent / "fixtures" / "scene_packed"
FAST = ["segmentation.kind=oracle", "scoring.kind=antipodal", "candidates.num_samples=200"]


@pytest.fixture(scope="module")
def pipeline():
    return GraspPipeline(load_config(None, FAST))


def test_pipeline_gives_one_grasp_per_object_in_world_frame(pipeline):
    frame = io.read_scene(FIXTURE)
    r = pipeline.run(frame)
    ids = sorted(int(i) for i in r.grasps.instance_ids)
    assert ids == sorted(o.instance_id for o in frame.objects)
    # Best first: the depth-tolerant grasps, then the rest, each by score.
    tolerant = r.grasps_depth_tolerant
    assert tolerant.shape == (len(r.grasps),) and tolerant.any()
    assert np.all(np.diff(tolerant.astype(int)) <= 0)
    for group in (tolerant, ~tolerant):
        assert np.all(np.diff(r.grasps.scores[group]) <= 0)
    # Each chosen grasp's centre lies on or near its object's true position, above the table.
    poses = {o.instance_id: o.T_world_object for o in frame.objects}
    for i, p in zip(r.grasps.instance_ids, r.grasps.positions):
        assert np.linalg.norm(p[:2] - poses[int(i)][:2, 3]) < 0.06 and p[2] > 0
    assert set(r.timing_s) >= {"segmentation", "cloud", "candidates", "descriptors", "scoring", "screening",
                               "total"}


def test_threads_change_the_speed_not_the_grasps():
    """Objects, screening parts and image parts run side by side with runtime.threads, each from
    its own seeded stream: every candidate, score and chosen grasp is the same at 1 and 2 threads."""
    frame = io.read_scene(FIXTURE)
    runs = []
    for threads in (1, 2):
        cfg = load_config(None, ["segmentation.kind=oracle", "candidates.num_samples=300",
                                 f"runtime.threads={threads}"])
        runs.append(GraspPipeline(cfg).run(frame))
    one, two = runs
    assert len(one.candidates) >= 128  # enough for screening and images to split in two
    for a, b in ((one.candidates, two.candidates), (one.grasps, two.grasps)):
        assert np.array_equal(a.poses, b.poses) and np.array_equal(a.instance_ids, b.instance_ids)
        assert np.allclose(a.scores, b.scores, atol=1e-6)


def test_images_scored_a_few_batches_at_a_time_give_the_scores_of_one_pass(monkeypatch):
    """The pipeline images and scores its candidates IMAGE_BATCHES_AT_ONCE scorer batches at a
    time (a memory bound): with chunks of 32 the scores and chosen grasps are those of one chunk."""
    import mrgpd.pipeline as pipeline_module
    frame = io.read_scene(FIXTURE)
    cfg = load_config(None, ["segmentation.kind=oracle", "candidates.num_samples=300", "runtime.threads=1",
                             "scoring.batch_size=32"])
    runs = []
    for at_once in (1, 10_000):
        monkeypatch.setattr(pipeline_module, "IMAGE_BATCHES_AT_ONCE", at_once)
        runs.append(GraspPipeline(cfg).run(frame))
    chunked, whole = runs
    assert len(whole.candidates) > 3 * 32   # several chunks
    for a, b in ((chunked.candidates, whole.candidates), (chunked.grasps, whole.grasps)):
        assert np.array_equal(a.poses, b.poses) and np.array_equal(a.scores, b.scores)


def test_stages_passed_in_are_the_ones_run_and_torch_threads_are_put_back():
    """GraspPipeline(cfg, sampler=..., selector=...) runs the stages it is given: a selector made
    with screening off chooses what a pipeline configured with screening off chooses, and the
    sampler given is the one that made the candidates. torch's threads are the run's only."""
    import torch

    frame = io.read_scene(FIXTURE)
    before = torch.get_num_threads()
    cfg = load_config(None, FAST + [f"runtime.threads={1 if before > 1 else 2}"])  # not the process's count
    off = with_values(cfg, {"screening.enabled": False})
    gripper = GripperGeometry.load(cfg.gripper)
    made = []

    class RecordingSampler(CandidateSampler):
        def sample(self, *args, **kwargs):
            made.append(super().sample(*args, **kwargs))
            return made[-1]

    class RecordingSelector(GraspSelector):
        def screen(self, grasps, *args):
            screened.append(self.cfg.enabled)
            return super().screen(grasps, *args)

    screened = []
    given = GraspPipeline(cfg, sampler=RecordingSampler(cfg.candidates, cfg.perception, gripper),
                          selector=RecordingSelector(off.screening, cfg.candidates, gripper)).run(frame)
    assert torch.get_num_threads() == before
    configured = GraspPipeline(off).run(frame)
    assert screened == [False] and len(made) == 1 and len(made[0]) == len(given.candidates) > 0
    assert np.array_equal(given.grasps.poses, configured.grasps.poses)


def test_target_and_order(pipeline):
    frame = io.read_scene(FIXTURE)
    labels = [o.label for o in frame.objects]
    r = pipeline.run(frame, target="mug")
    assert len(r.grasps) == labels.count("mug")
    assert {o.label for o in r.objects} == {"mug"}
    order = ["bottle", "prism"]
    r = pipeline.run(frame, target=order)
    got = [r.labels()[int(i)] for i in r.grasps.instance_ids]
    assert got == sorted(got, key=order.index)


def test_an_object_the_segmenter_missed_is_still_grasped():
    """A segmenter that misses the bottle: its points become an "object" instance, which gets a
    grasp; the segmenter's own masks are still told apart (evaluate scores those)."""
    from mrgpd.segmentation.oracle import OracleSegmenter
    from mrgpd.types import InstanceMasks

    class MissesTheBottle(OracleSegmenter):
        def segment(self, frame):
            m = super().segment(frame)
            keep = [k for k, label in enumerate(m.labels) if label != "bottle"]
            return InstanceMasks(m.masks[keep], m.instance_ids[keep], [m.labels[k] for k in keep], m.scores[keep])

    frame = io.read_scene(FIXTURE)
    bottle = next(o for o in frame.objects if o.label == "bottle")
    r = GraspPipeline(load_config(None, FAST), segmenter=MissesTheBottle()).run(frame)
    assert r.num_unexplained >= 1 and "bottle" not in r.segmenter_masks().labels
    assert len(r.segmenter_masks()) == len(frame.objects) - 1
    found = [o for o in r.objects if o.label == "object"]
    on_bottle = (frame.instances.reshape(-1) == bottle.instance_id)
    assert found and max(on_bottle[o.pixel_index].mean() for o in found) > 0.9
    chosen = {r.labels()[int(i)] for i in r.grasps.instance_ids}
    assert "object" in chosen
    # Off: the bottle is simply not there.
    cfg = load_config(None, FAST + ["segmentation.unexplained_clusters=false"])
    r = GraspPipeline(cfg, segmenter=MissesTheBottle()).run(frame)
    assert r.num_unexplained == 0 and "object" not in {o.label for o in r.objects}


def test_planner_api_camera_frame(pipeline):
    frame = io.read_scene(FIXTURE)
    planner = GraspPlanner(load_config(None, FAST))
    world = planner.plan(frame)
    camera = planner.plan(frame, frame_out="camera")
    np.testing.assert_allclose(frame.T_world_camera @ camera.poses, world.poses, atol=1e-9)


def test_detect_command_writes_contract_json(tmp_path):
    out = tmp_path / "d.json"
    args = ["detect", str(FIXTURE), "--json", str(out), "--masks", str(tmp_path / "m.png"),
            "--vis", str(tmp_path / "v.png")]
    for s in FAST:
        args += ["--set", s]
    assert main(args) == 0
    doc = json.loads(out.read_text())
    assert {"frame", "T_world_camera", "timing_s", "objects", "grasps"} <= set(doc)
    assert len(doc["grasps"]) == len(doc["objects"]) == 4
    g = doc["grasps"][0]
    assert {"instance_id", "label", "position", "quaternion_xyzw", "width", "score"} <= set(g)
    ids = io.decode_png((tmp_path / "m.png").read_bytes(), "m.png")
    assert ids.dtype == np.uint16 and set(np.unique(ids)) == {0, 1, 2, 3, 4}
    assert (tmp_path / "v.png").stat().st_size > 1000


def test_detect_bad_input_exit_2(tmp_path, capsys):
    assert main(["detect", str(tmp_path / "nope"), "--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert "not found" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert main(["detect", str(FIXTURE), "--json", str(tmp_path / "x.json"), "--target", "spaceship",
                 "--set", "segmentation.kind=geometric", "--set", "scoring.kind=antipodal"]) == 2
    assert "unknown class 'spaceship'" in capsys.readouterr().err


def test_detect_on_real_cloud_closes_across_the_can(tmp_path, shared_file):
    path = shared_file("real/krylon.pcd")
    out = tmp_path / "k.json"
    assert main(["detect", str(path), "--json", str(out), "--all", "--set", "scoring.kind=antipodal",
                 "--set", "candidates.num_samples=100"]) == 0
    grasps = json.loads(out.read_text())["grasps"]
    assert len(grasps) >= 20
    widths = np.array([g["width"] for g in grasps])
    assert np.median(widths) > 0.045  # across a 5.6 cm can, not along a chord at its rim


def test_bench_grasp_stage_on_a_shipped_view(tmp_path):
    """`mrgpd bench grasp-stage` runs end to end on a camera-frame cloud and reports its stages."""
    from mrgpd.perception import depth_to_points

    points_camera, _ = depth_to_points(io.read_scene(FIXTURE))
    cloud = tmp_path / "view.pcd"
    io.write_cloud(cloud, points_camera[points_camera[:, 2] < 1.0])
    out = tmp_path / "b.json"
    assert main(["bench", "grasp-stage", "--cloud", str(cloud), "--samples", "80", "--repeats", "1",
                 "--json", str(out), "--set", "scoring.kind=antipodal"]) == 0
    doc = json.loads(out.read_text())
    assert doc["candidates"] > 0 and doc["counts"]["table_plane"] is not None
    assert set(doc["timing_s"]) >= {"preprocess", "candidates", "descriptors", "scoring", "total"}


def test_bench_finds_the_candidates_detect_finds_on_a_real_scan(tmp_path, shared_file):
    """One stage runner: the grasp-stage bench runs detect's point-cloud path, so on a merged real
    scan (camera inside the cloud's box) it finds the same candidates, not none."""
    cloud = shared_file("real/krylon.pcd")
    common = ["--set", "scoring.kind=antipodal", "--set", "runtime.threads=1"]
    assert main(["detect", str(cloud), "--json", str(tmp_path / "d.json"), "--all", "--set",
                 "candidates.num_samples=60", *common]) == 0
    assert main(["bench", "grasp-stage", "--cloud", str(cloud), "--samples", "60", "--repeats", "1",
                 "--json", str(tmp_path / "b.json"), *common]) == 0
    detected = json.loads((tmp_path / "d.json").read_text())["grasps"]
    bench = json.loads((tmp_path / "b.json").read_text())
    assert bench["candidates"] == len(detected) > 0 and bench["samples"] == 60
    with np.load(tmp_path / "b.grasps.npz") as z:
        assert np.allclose(np.sort(z["poses"][:, :3, 3], axis=0), np.sort([g["position"] for g in detected], axis=0))


def test_sim_trials_giga_protocol_over_seeds(tmp_path):
    """--protocol giga --seeds: the preset is what ran, each seed summarised with its interval,
    mean and sd over the seeds, every attempt tagged with its base seed."""
    out = tmp_path / "g.json"
    args = ["sim-trials", "--protocol", "giga", "--scene-type", "packed", "--objects", "1", "--rounds", "1",
            "--seeds", "0-1", "--json", str(out), "--split", "test"]
    for s in FAST:
        args += ["--set", s]
    assert main(args) == 0
    doc = json.loads(out.read_text())
    assert doc["protocol"] == "giga" and doc["config"]["gripper"] == "panda_mesh"
    assert doc["config"]["camera"]["gp_interpolation"] == "bilinear"
    assert [s["seed"] for s in doc["per_seed"]] == [0, 1] and doc["rounds"] == 2
    assert doc["across_seeds"]["success_rate"]["mean"] == pytest.approx(
        np.mean([s["success_rate"] for s in doc["per_seed"]]))
    assert "objects_knocked_out" in doc and doc["declutter_rate"] == pytest.approx(doc["successes"] / doc["objects_total"])
    records = [json.loads(x) for x in (tmp_path / "g.attempts.jsonl").read_text().splitlines()]
    assert {r["base_seed"] for r in records} == {0, 1}
