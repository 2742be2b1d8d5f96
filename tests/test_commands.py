"""record, train-seg, serve and demo through the `mrgpd` command, small enough for seconds."""
import json
import os
import re
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest

from mrgpd import io
from mrgpd.cli import main
from mrgpd.config import Config
from mrgpd.sim.objects import resolve_mesh

from test_segmentation import TINY_SEG  # the same small segmentation network

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """`mrgpd record`: one noiseless packed scene of two test-split objects."""
    out = tmp_path_factory.mktemp("rec")
    assert main(["record", "--out", str(out / "ds"), "--scenes", "1", "--scene-type", "packed", "--objects", "2",
                 "--seed", "4", "--split", "test", "--json", str(out / "rec.json"), "--set", "camera.noise=none"]) == 0
    return out


def test_record_writes_a_scene_the_readers_take(recorded):
    summary = json.loads((recorded / "rec.json").read_text())
    assert (summary["scenes"], summary["scene_type"], summary["objects"], summary["split"]) == (1, "packed", 2, "test")
    (scene,) = io.list_scenes(recorded / "ds")
    frame = io.read_scene(scene)
    assert frame.color.shape == (480, 640, 3) and frame.depth_m.shape == (480, 640)
    assert len(frame.objects) == 2 and all(resolve_mesh(o.mesh).exists() for o in frame.objects)
    seen = set(np.unique(frame.instances).tolist()) - {0}
    assert seen <= {o.instance_id for o in frame.objects} and len(seen) >= 1
    # The camera as configured: 0.6 m from the workspace centre, 60 degrees from vertical.
    eye = frame.T_world_camera[:3, 3]
    assert np.linalg.norm(eye) == pytest.approx(0.6, abs=0.1)
    assert json.loads((Path(scene) / "sim.json").read_text())["scene_type"] == "packed"


SMALL_SEG = ["--set", "runtime.precision=fp32"] + [x for k, v in TINY_SEG.items()
                                                   for x in ("--set", f"segmentation.{k}={v}")]


def train_one_step(recorded, tmp_path):
    run, weights = tmp_path / "run", tmp_path / "seg.pt"
    assert main(["train-seg", "--data", str(recorded / "ds"), "--out", str(run), "--steps", "1",
                 "--val", str(recorded / "ds"), "--export", str(weights), "--json", str(tmp_path / "r.json"),
                 "--set", "train_seg.batch=1", "--set", "train_seg.val_scenes=1", "--set", "train_seg.val_every=1",
                 "--set", "train_seg.checkpoint_every=1", "--set", "train_seg.warmup=1"] + SMALL_SEG) == 0
    return run, weights


def test_train_seg_a_step_on_the_recorded_scene_resume_and_export(recorded, tmp_path):
    """train-seg through the command: a step with validation and an fp16 export, a resumed second
    step, an export from the checkpoint alone, and the exported weights segment a frame."""
    import math

    import torch

    from mrgpd.config import load_config
    from mrgpd.segmentation.datasets import object_set_class_names
    from mrgpd.segmentation.maskrcnn import MaskRCNNSegmenter, load_weights

    run, weights = train_one_step(recorded, tmp_path)
    result = json.loads((tmp_path / "r.json").read_text())
    assert result["step"] == 1 and Path(result["exported"]) == weights and (run / "last.pt").exists()
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    val = [x["val"] for x in log if "val" in x]
    assert val and {"mask_ap", "precision", "recall"} <= set(val[0])
    exported = torch.load(weights, weights_only=True)
    # The object set's classes, then the generic class every other shape is trained as.
    assert exported["class_names"] == object_set_class_names(Config()) + ["object"]
    assert all(v.dtype == torch.float16 for v in exported["state_dict"].values() if v.is_floating_point())
    assert all(v.dtype == torch.float32 for v in load_weights(weights)["state_dict"].values() if v.is_floating_point())
    # resumed to step 2: the log goes on from step 1
    assert main(["train-seg", "--data", str(recorded / "ds"), "--out", str(run), "--resume", str(run / "last.pt"),
                 "--steps", "2", "--set", "train_seg.batch=1", "--set", "train_seg.log_every=1"] + SMALL_SEG) == 0
    losses = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if '"loss"' in x]
    assert [x["step"] for x in losses][-1] == 2 and all(math.isfinite(x["loss"]) for x in losses)
    # an export from the checkpoint alone, without data, loaded as the segmenter loads weights
    assert main(["train-seg", "--resume", str(run / "last.pt"), "--steps", "0", "--export", str(tmp_path / "w2.pt"),
                 "--out", str(run), "--json", str(tmp_path / "e.json")] + SMALL_SEG) == 0
    assert json.loads((tmp_path / "e.json").read_text())["step"] == 2
    cfg = load_config(None, [x for x in SMALL_SEG if x != "--set"])
    seg = MaskRCNNSegmenter(cfg, weights=tmp_path / "w2.pt")
    (scene,) = io.list_scenes(recorded / "ds")
    assert seg.class_names == exported["class_names"] and seg.segment(io.read_scene(scene)).masks.shape[1:] == (480, 640)


def test_train_seg_weights_drive_detect(recorded, tmp_path):
    run, weights = train_one_step(recorded, tmp_path)
    (scene,) = io.list_scenes(recorded / "ds")
    out = tmp_path / "d.json"
    assert main(["detect", str(scene), "--json", str(out), "--set", f"segmentation.weights={weights}",
                 "--set", "scoring.kind=antipodal", "--set", "candidates.num_samples=40"] + SMALL_SEG) == 0
    assert {"frame", "objects", "grasps"} <= set(json.loads(out.read_text()))


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_serve_command_listens_answers_and_stops_on_interrupt(stop):
    """Ctrl-C and SIGTERM stop the service with exit 0, also when it starts with SIGINT ignored
    (as a background job of a script starts)."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "mrgpd.cli", "serve", "--port", "0",
                             "--set", "segmentation.kind=geometric", "--set", "scoring.kind=antipodal"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        line = proc.stdout.readline()
        match = re.search(r"listening on (http://127\.0\.0\.1:\d+)", line)
        assert match, (line, proc.stderr.read() if proc.poll() is not None else "")
        with urllib.request.urlopen(match.group(1) + "/v1/health", timeout=60) as r:
            assert r.status == 200 and json.loads(r.read()) == {"status": "ok"}
        proc.send_signal(stop)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()



def test_demo_command_one_object_writes_its_picture_and_json(tmp_path):
    vis, out = tmp_path / "demo.png", tmp_path / "demo.json"
    assert main(["demo", "--objects", "1", "--seed", "3", "--segmenter", "oracle", "--vis", str(vis),
                 "--json", str(out), "--set", "scoring.kind=antipodal", "--set", "candidates.num_samples=40"]) == 0
    doc = json.loads(out.read_text())
    attempts = doc["attempts_list"]
    executed = [a for a in attempts if a["reason"] != "no_grasp"]
    assert doc["rounds"] == 1 and doc["objects_total"] == 1 and doc["attempts"] == len(executed) >= 1
    assert doc["successes"] == sum(a["success"] for a in executed)
    picture = cv2.imread(str(vis))
    # The 640 x 480 view with the legend panel beside it (mrgpd.vis.draw_scene).
    assert picture is not None and picture.shape[0] == 480 and picture.shape[1] > 640 and picture.shape[2] == 3


@pytest.mark.slow
def test_demo_command_as_make_demo_runs_it(tmp_path):
    """The shipped Mask R-CNN at the default precision: minutes on a CPU without bf16 support."""
    out = tmp_path / "demo.json"
    assert main(["demo", "--vis", str(tmp_path / "demo.png"), "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["objects_total"] == 5 and doc["attempts"] >= 1


@pytest.mark.parametrize("argv, key", [
    (["train-seg", "--data", "d", "--lr", "1e-4"], "train_seg.lr=1e-4"),
    (["train-seg", "--data", "d", "--checkpoint-every", "50"], "train_seg.checkpoint_every=50"),
    (["train-scorer", "--data", "d", "--batch-size", "64"], "train_scorer.batch_size=64"),
    (["train-scorer", "--data", "d", "--threads", "2"], "runtime.threads=2"),
])
def test_training_flags_that_became_config_keys_name_their_key(argv, key, capsys):
    """Training options live in the config's train_seg / train_scorer sections; an old flag says where."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and f"is now a config key: --set {key}" in capsys.readouterr().err
