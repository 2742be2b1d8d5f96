import numpy as np
import pytest
import torch

from mrgpd.config import Config, with_values
from mrgpd.descriptors import grasp_images_for
from mrgpd.errors import InputError
from mrgpd.gripper import GripperGeometry
from mrgpd.scoring import Scorer, load_scorer
from mrgpd.scoring.cnn_onnx import OnnxCNNScorer
from mrgpd.scoring.cnn import CNNScorer, LeNetScorerNet, default_weights_path, load_net, save_weights
from mrgpd.scoring.heuristic import AntipodalHeuristicScorer
from mrgpd.scoring.train import binary_metrics, split_by_scene
from mrgpd.types import GraspSet, ObjectCloud

import grasp_fixtures
from grasp_fixtures import VIEWPOINT, air_grasp, box_cloud, edge_grasp, good_grasp
from mrgpd.geometry import make_transform

GRIPPER = GripperGeometry.load("panda")
SHIPPED = default_weights_path(15)


def grasp_set(*grasps):
    return GraspSet(np.stack([g[0] for g in grasps]), [g[1] for g in grasps])


def fixture_images(cfg: Config, grasps: GraspSet) -> np.ndarray:
    """The pipeline's images of `grasps` on the partial view of the box on its table."""
    points, normals = box_cloud()
    cloud = ObjectCloud(0, "scene", points, normals, np.full(len(points), -1))
    return grasp_images_for(cloud, grasps, GRIPPER, cfg.descriptors, VIEWPOINT)


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "w.pt"
    save_weights(path, LeNetScorerNet(15, 60).eval(), {"note": "untrained"})
    return path


def test_cnn_scorer_runs_on_an_empty_batch(random_weights):
    scorer = CNNScorer(random_weights, "bf16", "cpu")
    out = scorer.score(np.zeros((0, 15, 60, 60), np.uint8))
    assert out.shape == (0,)
    assert isinstance(scorer, Scorer)


@pytest.mark.parametrize("precision", ["bf16", "fp32"])
def test_cnn_scores_are_probabilities_and_batching_does_not_change_them(random_weights, precision):
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (7, 15, 60, 60)).astype(np.uint8)
    whole = CNNScorer(random_weights, precision, "cpu", batch_size=512).score(images)
    pieces = CNNScorer(random_weights, precision, "cpu", batch_size=3).score(images)
    assert whole.shape == (7,) and np.all((whole >= 0) & (whole <= 1))
    np.testing.assert_allclose(whole, pieces, atol=1e-2 if precision == "bf16" else 1e-6)
    # float images in [0, 1] and uint8 images mean the same thing
    as_float = CNNScorer(random_weights, precision, "cpu").score(images.astype(np.float32) / 255)
    np.testing.assert_allclose(as_float, whole, atol=1e-2 if precision == "bf16" else 1e-5)


def test_weights_round_trip_in_fp16(random_weights, tmp_path):
    net, blob = load_net(random_weights)
    assert all(v.dtype == torch.float16 for v in blob["state_dict"].values() if v.is_floating_point())
    assert all(p.dtype == torch.float32 for p in net.parameters())
    with pytest.raises(InputError, match="not found"):
        load_net(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="not a scorer weights file"):
        load_net(tmp_path / "junk.pt")


def test_cnn_rejects_images_of_the_wrong_shape(random_weights):
    with pytest.raises(InputError, match="expected images"):
        CNNScorer(random_weights, "fp32", "cpu").score(np.zeros((2, 3, 60, 60), np.uint8))


def test_shipped_weights_load_by_default_small_and_fp16():
    assert SHIPPED.exists(), "train them with `mrgpd train-scorer` (see README)"
    assert SHIPPED.stat().st_size < 1_000_000
    scorer = load_scorer(with_values(Config(), {"runtime.backend": "torch"}))
    assert isinstance(scorer, CNNScorer) and scorer.weights_path == SHIPPED
    default = load_scorer(Config())  # the default backend: the same weights on ONNX Runtime
    assert isinstance(default, OnnxCNNScorer) and default.weights_path == SHIPPED


def _yaw(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def labelled_box_grasps() -> tuple[GraspSet, np.ndarray]:
    """12 good and 12 bad grasps on the 5 x 5 x 8 cm box fixture, labelled from its geometry.

    Good: top-down across opposite faces (either pair: the box is square), 6 cm open,
    fingertips 3.5 to 4.5 cm below the 8 cm top. Bad: over bare table, fingertips above the
    top (nothing between them), a finger inside the box, and the corner grasp."""
    R_down = grasp_fixtures.R_DOWN
    good = [make_transform(_yaw(yaw) @ R_down, [0.0, 0.0, z])
            for yaw in (0.0, np.pi / 2, np.pi, 3 * np.pi / 2) for z in (0.06, 0.065, 0.07)]
    bad = [make_transform(_yaw(yaw) @ R_down, [x, y, 0.03])
           for yaw in (0.0, np.pi / 2) for x, y in ((0.0, 0.1), (0.1, 0.0), (-0.1, 0.05), (0.08, 0.08))]
    bad += [make_transform(R_down, [0.0, 0.0, 0.115]), make_transform(_yaw(np.pi / 2) @ R_down, [0.0, 0.0, 0.12])]
    bad += [make_transform(R_down, [0.0, 0.025, 0.075])]   # the -y finger at y = -2 cm: inside the box
    bad += [edge_grasp()[0]]
    poses = np.stack(good + bad)
    return GraspSet(poses, np.full(len(poses), 0.06)), np.r_[np.ones(len(good)), np.zeros(len(bad))]


@pytest.mark.parametrize("channels", [15, 3])
def test_shipped_weights_rank_a_labelled_set(channels):
    """The ranking of a balanced labelled set, computed here (not the training run's figure):
    the planner ranks candidates by score and thresholds none, so what is held is the order.
    Every good grasp scores at least 0.85 and above every grasp over bare table; the area under
    the ROC curve is at least 0.95. The 15-channel scorer trained beside household objects
    (session 20) gives the eight empty hands over bare table 0.53-0.72 (the earlier one 0.22-0.37),
    hands the sampler never makes (it needs target points between the fingers): at 0.5 its
    accuracy on this set is 0.62, so a score is a rank here, not a probability."""
    cfg = with_values(Config(), {"descriptors.channels": channels, "runtime.precision": "fp32"})
    grasps, labels = labelled_box_grasps()
    scores = load_scorer(cfg).score(fixture_images(cfg, grasps), grasps)
    good, bad = scores[labels == 1], scores[labels == 0]
    auc = np.mean(good[:, None] > bad[None, :])
    assert auc >= 0.95, (auc, np.round(scores, 2))
    assert good.min() >= 0.85, np.round(scores, 2)
    assert good.min() > bad[:8].max()  # every good grasp above bare table


@pytest.mark.parametrize("channels,precision,backend", [(15, "bf16", "torch"), (15, "fp32", "torch"), (3, "bf16", "torch"),
                                                       (15, "fp32", "onnx"), (3, "fp32", "onnx")])
def test_shipped_weights_rank_an_antipodal_grasp_above_bad_ones(channels, precision, backend):
    cfg = with_values(Config(), {"descriptors.channels": channels, "runtime.precision": precision,
                                 "runtime.backend": backend})
    grasps = grasp_set(good_grasp(), edge_grasp(), air_grasp())
    scores = load_scorer(cfg).score(fixture_images(cfg, grasps), grasps)
    assert scores[0] > scores[1] and scores[0] > scores[2], scores


def test_heuristic_scorer_prefers_the_antipodal_grasp():
    points, normals = box_cloud(visible_only=False)
    cloud = ObjectCloud(0, "scene", points, normals, np.full(len(points), -1))
    grasps = grasp_set(good_grasp(), edge_grasp(), air_grasp())
    scorer = AntipodalHeuristicScorer(GRIPPER)
    s = scorer.score(None, grasps, cloud)
    assert s.shape == (3,) and np.all((s >= 0) & (s <= 1))
    assert s[0] >= 0.5 > max(s[1], s[2])
    assert scorer.score(None, GraspSet.empty(), cloud).shape == (0,)
    with pytest.raises(InputError, match="needs"):
        scorer.score(None, grasps, None)


def test_load_scorer_kinds():
    s = load_scorer(with_values(Config(), {"scoring.kind": "antipodal"}))
    assert isinstance(s, AntipodalHeuristicScorer) and not s.needs_images
    with pytest.raises(InputError, match="scoring.kind"):
        load_scorer(with_values(Config(), {"scoring.kind": "magic"}))
    cfg = with_values(Config(), {"descriptors.channels": 3, "scoring.weights": str(SHIPPED)})
    with pytest.raises(InputError, match="descriptors.channels"):
        load_scorer(cfg)


def test_metrics_and_scene_split():
    m = binary_metrics(np.array([0.9, 0.8, 0.2, 0.6]), np.array([1, 0, 0, 1]))
    assert m["accuracy"] == 0.75 and m["precision"] == 2 / 3 and m["recall"] == 1.0
    assert m["auc"] == 0.75   # positives 0.9, 0.6 vs negatives 0.8, 0.2: 3 of 4 pairs ordered
    tr, va, te = split_by_scene(np.array([0, 0, 1, 5, 10, 11, 15]), 10)
    assert list(va) == [0, 1, 4] and list(te) == [3, 6] and list(tr) == [2, 5]


def test_tiny_gen_grasp_data_train_scorer_and_resume_through_the_commands(tmp_path):
    """Seconds, not minutes: three one-object scenes (scene 0 validates, scene 1 tests, scene 2
    trains, as split_by_scene says for holdout_every 3), three samples of each class per scene,
    one grasp of each class executed; one epoch, then a resume to the second."""
    import json

    from mrgpd.cli import main
    from mrgpd.scoring.dataset import load_shards

    data = tmp_path / "data"
    assert main(["gen-grasp-data", "--out", str(data), "--scenes", "3", "--seed", "3", "--per-class", "3",
                 "--samples", "12", "--max-candidates", "60", "--execute", "1", "--set", "sim.objects=1"]) == 0
    d = load_shards(data)
    assert d["images"].dtype == np.uint8 and d["images"].shape[1:] == (15, 60, 60)
    assert len(d["labels"]) == len(d["scene"]) == len(d["images"])
    for scene in np.unique(d["scene"]):                    # balanced within every scene
        labels = d["labels"][d["scene"] == scene]
        assert labels.sum() * 2 == len(labels) == 6
    assert set(d["scene"].tolist()) == {0, 1, 2}
    summary = json.loads((data / "summary.json").read_text())
    assert summary["samples"] == len(d["labels"]) and summary["positives"] == int(d["labels"].sum())
    assert summary["physical"]["executed"] == summary["physical"]["executed_positive"] * 2 > 0
    assert main(["gen-grasp-data", "--out", str(data), "--scenes", "1"]) == 2   # refuses to mix runs
    run, w = tmp_path / "run", tmp_path / "w.pt"
    split = ["--set", "train_scorer.holdout_every=3"]
    assert main(["train-scorer", "--data", str(data), "--out", str(run), "--epochs", "1", "--weights-out", str(w)]
                + split) == 0
    first = json.loads((run / "log.jsonl").read_text())
    assert first["epoch"] == 1 and first["lr"] == 1e-3 and first["test"]["n"] == 6 and first["val"]["n"] == 6
    assert main(["train-scorer", "--data", str(data), "--out", str(run), "--epochs", "2",
                 "--resume", str(run / "last.ckpt"), "--weights-out", str(w)] + split) == 0
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    # Continued, not restarted: epoch 2 of 2 on the cosine schedule, lr 1e-3 (1 + cos(pi / 2)) / 2.
    assert [x["epoch"] for x in log] == [1, 2] and log[1]["lr"] == pytest.approx(5e-4) and log[0] == first
    ck = torch.load(run / "last.ckpt", map_location="cpu", weights_only=False)
    assert ck["epoch"] == 2 and len(ck["history"]) == 2
    assert CNNScorer(w, "fp32", "cpu").score(d["images"][:4]).shape == (4,)


@pytest.mark.slow
def test_gen_grasp_data_and_train_scorer_end_to_end(tmp_path):
    """A few simulated scenes -> balanced labelled shards with physical checks -> a resumable training run."""
    from mrgpd.cli import main
    from mrgpd.scoring.dataset import load_shards

    data = tmp_path / "data"
    assert main(["gen-grasp-data", "--out", str(data), "--scenes", "6", "--seed", "3", "--per-class", "10",
                 "--samples", "60"]) == 0
    d = load_shards(data)
    assert d["images"].dtype == np.uint8 and d["images"].shape[1:] == (15, 60, 60)
    assert d["labels"].sum() * 2 == len(d["labels"]) > 0              # balanced per scene
    summary = __import__("json").loads((data / "summary.json").read_text())
    assert summary["physical"]["executed"] > 0 and 0 <= summary["physical"]["agreement"] <= 1
    assert main(["gen-grasp-data", "--out", str(data), "--scenes", "1"]) == 2   # refuses to mix runs
    run, w = tmp_path / "run", tmp_path / "w.pt"
    assert main(["train-scorer", "--data", str(data), "--out", str(run), "--epochs", "1",
                 "--weights-out", str(w)]) == 0
    assert main(["train-scorer", "--data", str(data), "--out", str(run), "--epochs", "2",
                 "--resume", str(run / "last.ckpt"), "--weights-out", str(w)]) == 0
    assert len((run / "log.jsonl").read_text().splitlines()) == 2
    assert CNNScorer(w, "fp32", "cpu").score(d["images"][:4]).shape == (4,)
