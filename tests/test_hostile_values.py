"""Hostile values (issue 33): sizes and counts over their budgets, seeds, gripper files,
intrinsics, cloud headers and coordinates, depth blocks and training checkpoints. Each is
refused with a one-line InputError naming the file or field, within a second, before anything
is allocated; the shipped configs, grippers and scenes still load."""
from __future__ import annotations

import dataclasses
import json
import shutil
import struct
import time
import typing
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import yaml

from mrgpd import io
from mrgpd.cli import main
from mrgpd.config import _BUDGETS, _FLOORS, _POSITIVE, Config, load_config
from mrgpd.errors import InputError
from mrgpd.gripper import GripperGeometry, gripper_path

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = Path(__file__).parent / "fixtures" / "scene_packed"


@contextmanager
def refused(*needles: str, seconds: float = 1.0):
    """The block raises a one-line InputError holding every needle, within `seconds`."""
    t = time.perf_counter()
    with pytest.raises(InputError) as e:
        yield
    assert time.perf_counter() - t < seconds
    msg = str(e.value)
    assert "\n" not in msg, msg
    for n in needles:
        assert n in msg, msg


def one_line_exit_2(capsys, *argv) -> str:
    t = time.perf_counter()
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert time.perf_counter() - t < 5.0
    return lines[0]


# ---- 1. config budgets ----------------------------------------------------------------------

BUDGETED = [(s, k, v) for s, keys in _BUDGETS.items() for k, v in keys.items()]
FLOORED = [(s, k, v) for s, keys in _FLOORS.items() for k, v in keys.items()]


def test_every_budgeted_key_exists_and_its_default_is_within():
    cfg = Config()
    for section, key, limit in BUDGETED:
        assert getattr(getattr(cfg, section), key) <= limit, (section, key)
    for section, key, floor in FLOORED:
        assert getattr(getattr(cfg, section), key) >= floor, (section, key)


def test_every_positive_count_has_a_budget():
    """A count key added later gets a budget too; only step intervals and a modulus allocate nothing."""
    intervals = {"train_seg.val_every", "train_seg.checkpoint_every", "train_seg.log_every",
                 "train_scorer.holdout_every"}
    cfg = Config()
    counts = set()
    for section, keys in _POSITIVE.items():
        hints = typing.get_type_hints(type(getattr(cfg, section)))
        counts |= {f"{section}.{k}" for k in keys if hints[k] is int}
    assert counts - intervals <= {f"{s}.{k}" for s, k, _ in BUDGETED}


@pytest.mark.parametrize("section,key,limit", BUDGETED, ids=[f"{s}.{k}" for s, k, _ in BUDGETED])
def test_budgeted_key_over_its_limit_is_refused(section, key, limit):
    over = limit + 1 if isinstance(limit, int) else limit * 1.5
    with refused(f"{section}.{key}", str(limit), "--set"):
        load_config(None, [f"{section}.{key}={over}"])
    for huge in (10 ** 12, 2 ** 63):  # the values that would allocate gigabytes, far past the limit
        with refused(f"{section}.{key}"):
            load_config(None, [f"{section}.{key}={huge}"])
    assert getattr(getattr(load_config(None, [f"{section}.{key}={limit}"]), section), key) == limit


@pytest.mark.parametrize("section,key,floor", FLOORED, ids=[f"{s}.{k}" for s, k, _ in FLOORED])
def test_floored_key_below_its_floor_is_refused(section, key, floor):
    for small in (floor / 2, 1e-300):
        with refused(f"{section}.{key}", "at least"):
            load_config(None, [f"{section}.{key}={small}"])


def test_budget_holds_in_config_files_too(tmp_path):
    p = tmp_path / "big.yaml"
    p.write_text("candidates:\n  num_orientations: 100000\n")
    with refused(str(p), "candidates.num_orientations", "64"):
        load_config(p)


def test_budget_on_the_command_line(capsys):
    line = one_line_exit_2(capsys, "detect", FIXTURE, "--json", "/dev/null/x.json",
                           "--set", "perception.normal_max_nn=100000000")
    assert "perception.normal_max_nn" in line and "1000" in line


def test_shipped_configs_load():
    load_config(ROOT / "configs" / "default.yaml")
    for preset in sorted((ROOT / "configs" / "protocols").glob("*.yaml")):
        load_config(preset)
        load_config(None, [f"sim.protocol={preset.stem}"])


# ---- 2. seeds -------------------------------------------------------------------------------

def test_seed_ranges_are_bounded_before_they_are_expanded():
    from mrgpd.commands.sim_trials import parse_seeds

    assert parse_seeds("0-4") == [0, 1, 2, 3, 4] and parse_seeds("3,1") == [3, 1]
    assert len(parse_seeds("0-999")) == 1000
    for text in ("0-100000000", "0-1000", f"0-{10 ** 30}"):
        with refused("--seeds", "1000"):
            parse_seeds(text)
    for text in ("-1", "5-3", "1,1", "a-b", "", f"{2 ** 32}", f"0,{2 ** 40}"):
        with refused("--seeds"):
            parse_seeds(text)


@pytest.mark.parametrize("argv", [["--seed", "-1"], ["--seed", str(2 ** 32)], ["--seeds", "0-100000000"]])
def test_sim_trials_bad_seed_is_one_line(tmp_path, capsys, argv):
    line = one_line_exit_2(capsys, "sim-trials", "--rounds", "1", "--objects", "1", "--json", tmp_path / "t.json",
                           *argv)
    assert argv[0] in line


@pytest.mark.parametrize("argv", [["record", "--scenes", "1", "--out", "{tmp}/rec"], ["demo", "--vis", "{tmp}/d.png"],
                                  ["gen-grasp-data", "--scenes", "1", "--out", "{tmp}/g"]])
def test_every_seeded_command_refuses_a_negative_seed(tmp_path, capsys, argv):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    line = one_line_exit_2(capsys, *argv, "--seed", "-1")
    assert "--seed" in line
    assert not any(tmp_path.iterdir())  # refused before any work


# ---- 3. gripper files -----------------------------------------------------------------------

NUMERIC_FIELDS = ["max_width", "min_width", "finger_depth", "finger_thickness", "hand_height", "palm_depth",
                  "palm_height", "base_to_grasp_center", "mass_kg", "finger_force_n", "finger_friction", "palm_width"]
BAD_NUMBERS = [0, 0.0, -0.01, float("inf"), float("-inf"), float("nan"), True, "0.05", [0.05], 1e300, 1e7]


def write_hand(tmp_path: Path, **fields) -> Path:
    d = yaml.safe_load(gripper_path("panda").read_text())
    d.update(fields)
    p = tmp_path / "hand.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


@pytest.mark.parametrize("field", NUMERIC_FIELDS)
def test_bad_gripper_number_is_refused_naming_the_field(tmp_path, field):
    for value in BAD_NUMBERS:
        p = write_hand(tmp_path, **{field: value})
        with refused(str(p), f"'{field}'"):
            GripperGeometry.load(p)


@pytest.mark.parametrize("field", [f for f in NUMERIC_FIELDS if f not in ("mass_kg", "finger_force_n",
                                                                         "finger_friction")])
def test_gripper_sizes_in_millimetres_are_refused(tmp_path, field):
    p = write_hand(tmp_path, **{field: 80})
    with refused(str(p), f"'{field}'", "millimetres"):
        GripperGeometry.load(p)


def test_gripper_widths_must_be_consistent(tmp_path):
    for lo, hi in ((0.09, 0.08), (0.08, 0.08)):
        p = write_hand(tmp_path, min_width=lo, max_width=hi)
        with refused(str(p), "'min_width'", "max_width"):
            GripperGeometry.load(p)


@pytest.mark.parametrize("field,value", [("flange_xyz", [0.0, 0.0, 1e9]), ("tcp_xyz", [float("inf"), 0, 0]),
                                         ("tcp_rpy", [float("nan"), 0, 0]), ("flange_rpy", [True, 0, 0]),
                                         ("name", 7), ("name", "")])
def test_bad_gripper_frame_or_name_is_refused(tmp_path, field, value):
    p = write_hand(tmp_path, **{field: value})
    with refused(str(p), f"'{field}'"):
        GripperGeometry.load(p)


def test_gripper_file_that_is_not_a_mapping(tmp_path):
    p = tmp_path / "hand.yaml"
    for text in ("5\n", "- 1\n- 2\n", "just text\n"):
        p.write_text(text)
        with refused(str(p)):
            GripperGeometry.load(p)


def test_bad_gripper_through_the_flag_is_one_line(tmp_path, capsys):
    p = write_hand(tmp_path, min_width=0.2)
    line = one_line_exit_2(capsys, "detect", FIXTURE, "--json", tmp_path / "x.json", "--gripper", p)
    assert str(p) in line and "min_width" in line


def test_shipped_grippers_load():
    for p in sorted((ROOT / "configs" / "gripper").glob("*.yaml")):
        g = GripperGeometry.load(p)
        assert 0 < g.min_width < g.max_width


# ---- 4. intrinsics --------------------------------------------------------------------------

CAMERA = {"width": 640, "height": 480, "fx": 540.0, "fy": 540.0, "cx": 320.0, "cy": 240.0}


def open3d_K(fx=540.0, fy=540.0, cx=320.0, cy=240.0, skew=0.0, k22=1.0, k10=0.0) -> list:
    """Open3D's intrinsic_matrix: column-major."""
    return [fx, k10, 0.0, skew, fy, 0.0, cx, cy, k22]


def open3d(**k) -> dict:
    return {"width": 640, "height": 480, "intrinsic_matrix": open3d_K(**k)}


BAD_INTRINSICS = {
    "fx 1e300": (dict(CAMERA, fx=1e300), "'fx'"),
    "fx 1e-300": (dict(CAMERA, fx=1e-300), "'fx'"),
    "fy 1e9": (dict(CAMERA, fy=1e9), "'fy'"),
    "fx 10 px": (dict(CAMERA, fx=10.0), "'fx'"),
    "fx string": (dict(CAMERA, fx="540"), "'fx'"),
    "fx bool": (dict(CAMERA, fx=True), "'fx'"),
    "fx null": (dict(CAMERA, fx=None), "'fx'"),
    "cx outside": (dict(CAMERA, cx=6400.0), "principal point"),
    "width string": (dict(CAMERA, width="640"), "'width'"),
    "width 0": (dict(CAMERA, width=0), "'width'"),
    "height fraction": (dict(CAMERA, height=480.5), "'height'"),
    "K fx 1e300": (open3d(fx=1e300), "'fx'"),
    "K fx 1e-300": (open3d(fx=1e-300), "'fx'"),
    "K[2,2] 0": (open3d(k22=0.0), "'intrinsic_matrix'"),
    "K[2,2] 2": (open3d(k22=2.0), "'intrinsic_matrix'"),
    "K below diagonal": (open3d(k10=5.0), "'intrinsic_matrix'"),
    "K row-major": ({"width": 640, "height": 480, "intrinsic_matrix": [540.0, 0, 320.0, 0, 540.0, 240.0, 0, 0, 1]},
                    "'intrinsic_matrix'"),
    "K huge skew": (open3d(skew=300.0), "skew"),
    "K strings": ({"width": 640, "height": 480, "intrinsic_matrix": [str(v) for v in open3d_K()]},
                  "'intrinsic_matrix'"),
    "K bool": ({"width": 640, "height": 480, "intrinsic_matrix": open3d_K()[:8] + [True]}, "'intrinsic_matrix'"),
    "K nan": ({"width": 640, "height": 480, "intrinsic_matrix": open3d_K()[:8] + [float("nan")]},
              "'intrinsic_matrix'"),
    "K 8 numbers": ({"width": 640, "height": 480, "intrinsic_matrix": open3d_K()[:8]}, "'intrinsic_matrix'"),
    "K a string": ({"width": 640, "height": 480, "intrinsic_matrix": "540 0 0 0 540 0 320 240 1"},
                   "'intrinsic_matrix'"),
    "RealSense depth_scale string": ({"width": 640, "height": 480, "fx": 540, "fy": 540, "ppx": 320, "ppy": 240,
                                      "depth_scale": "0.001"}, "'depth_scale'"),
    "RealSense depth_scale bool": ({"width": 640, "height": 480, "fx": 540, "fy": 540, "ppx": 320, "ppy": 240,
                                    "depth_scale": True}, "'depth_scale'"),
    "RealSense fy string": ({"width": 640, "height": 480, "fx": 540, "fy": "540", "ppx": 320, "ppy": 240}, "'fy'"),
    "depth_scale inf": (dict(CAMERA, depth_scale=float("inf")), "'depth_scale'"),
}


@pytest.mark.parametrize("name", list(BAD_INTRINSICS))
def test_bad_intrinsics_are_refused_naming_the_field(name):
    d, field = BAD_INTRINSICS[name]
    with refused("K.json", field):
        io.parse_intrinsics(d, "K.json")
    if "intrinsic_matrix" not in d and "ppx" not in d:  # camera.json content, as a scene folder's
        with refused("camera.json", field):
            io.parse_camera(dict(d, depth_scale=d.get("depth_scale", 1000.0)), "camera.json")


def test_sane_intrinsics_are_accepted():
    for d in (CAMERA, open3d(), open3d(skew=0.1), {"width": 640, "height": 480, "fx": 615.0, "fy": 615.0,
                                                    "ppx": 322.1, "ppy": 238.4, "depth_scale": 0.001},
              json.loads((FIXTURE / "camera.json").read_text())):
        out = io.parse_intrinsics(d, "K.json")
        assert out["fx"] > 0 and out["depth_scale"] > 0


def test_bad_intrinsics_file_through_detect_is_one_line(tmp_path, capsys):
    k = tmp_path / "K.json"
    k.write_text(json.dumps(open3d(k22=0.0)))
    line = one_line_exit_2(capsys, "detect", "--color", FIXTURE / "color.png", "--depth", FIXTURE / "depth.png",
                           "--intrinsics", k, "--json", tmp_path / "x.json")
    assert str(k) in line and "intrinsic_matrix" in line


def test_shipped_scene_still_reads():
    frame = io.read_scene(FIXTURE)
    assert frame.depth_m.shape == (480, 640) and frame.intrinsics.fx == 540.0


# ---- 5. clouds and depth --------------------------------------------------------------------

XYZ = b"property float x\nproperty float y\nproperty float z\n"


def ply(tmp_path: Path, header: bytes, body: bytes, name: str = "c.ply") -> Path:
    p = tmp_path / name
    p.write_bytes(b"ply\n" + header + b"end_header\n" + body)
    return p


def three_points(binary: bool) -> bytes:
    pts = np.array([[0.0, 0.0, 0.5], [0.1, 0.0, 0.5], [0.0, 0.1, 0.5]], "<f4")
    return pts.tobytes() if binary else b"0 0 0.5\n0.1 0 0.5\n0 0.1 0.5\n"


@pytest.mark.parametrize("binary", [False, True])
def test_bad_ply_headers_are_refused(tmp_path, binary):
    fmt = b"format binary_little_endian 1.0\n" if binary else b"format ascii 1.0\n"
    body = three_points(binary)
    cases = [
        (fmt + b"element vertex -3\n" + XYZ, "count -3"),
        (fmt + b"element vertex -1\n" + XYZ, "count -1"),
        (fmt + b"element vertex 99999999999\n" + XYZ, "count 99999999999"),
        (fmt + b"element face -2\nproperty list uchar int vertex_indices\nelement vertex 3\n" + XYZ, "'face'"),
        (fmt + b"element vertex 3\nproperty float x\n" + XYZ, "two 'x' properties"),
        (fmt + b"element vertex 3\n" + XYZ + b"property uchar red\nproperty uchar red\n", "two 'red' properties"),
        (fmt + b"element vertex 3\n" + XYZ + b"element vertex 3\n" + XYZ, "two 'vertex' elements"),
        (fmt + b"property float x\nelement vertex 3\n" + XYZ, "before any 'element'"),
        (fmt + b"element vertex three\n" + XYZ, "malformed"),
    ]
    for header, needle in cases:
        p = ply(tmp_path, header, body)
        with refused(str(p), needle):
            io.read_cloud(p)
    assert len(io.read_cloud(ply(tmp_path, fmt + b"element vertex 3\n" + XYZ, body))[0]) == 3


def pcd(tmp_path: Path, header: str, body: bytes = b"0 0 0.5\n0.1 0 0.5\n0 0.1 0.5\n") -> Path:
    p = tmp_path / "c.pcd"
    p.write_bytes(header.encode() + body)
    return p


def test_bad_pcd_headers_are_refused(tmp_path):
    ok = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA ascii\n"
    assert len(io.read_cloud(pcd(tmp_path, ok))[0]) == 3
    cases = [
        (ok.replace("FIELDS x y z", "FIELDS x x z"), "twice"),
        (ok.replace("POINTS 3\n", "POINTS 3\nPOINTS 2\n"), "repeats the POINTS"),
        (ok.replace("POINTS 3\n", "").replace("WIDTH 3\nHEIGHT 1", "WIDTH -3\nHEIGHT -1"), "negative"),
        (ok.replace("POINTS 3", "POINTS -3"), "negative"),
        (ok.replace("POINTS 3", "POINTS 99999999999"), "99999999999 points"),
    ]
    for header, needle in cases:
        p = pcd(tmp_path, header)
        with refused(str(p), needle):
            io.read_cloud(p)


def cloud_with(far: float) -> np.ndarray:
    pts = np.random.default_rng(0).uniform(-0.1, 0.1, (300, 3))
    pts[:, 2] += 0.6
    pts[7] = [far, 0.0, 0.5]
    return pts


@pytest.mark.parametrize("far", [1e300, -1e300, 1e30, 2000.0, np.finfo(np.float64).max])
def test_cloud_point_far_out_is_refused(tmp_path, far):
    with refused("points", "point 7", "range"):
        io.check_cloud_scale(io.finite_points(cloud_with(far).tolist(), "points"), "points")
    p = io.write_cloud(tmp_path / "far.ply", cloud_with(far))
    with refused(str(p), "point 7"):
        io.check_cloud_scale(io.read_cloud(p)[0], str(p))


def test_cloud_point_far_out_through_detect_is_one_line(tmp_path, capsys):
    p = io.write_cloud(tmp_path / "far.ply", cloud_with(1e300))
    line = one_line_exit_2(capsys, "detect", p, "--json", tmp_path / "x.json")
    assert str(p) in line and "point 7" in line


@pytest.mark.parametrize("value, needle", [
    ([["0.1", 0.0, 0.5]] * 5, "strings"), ([[True, 0.0, 0.5]] * 5, "true/false"), ([[None, 0.0, 0.5]] * 5, "null"),
    ([[10 ** 400, 0.0, 0.5]], "expected numbers"), ([[[0.1], 0.0, 0.5]], "arrays")])
def test_python_api_points_of_other_types_are_refused(value, needle):
    """The Python API's points (GraspPipeline.run_cloud, the service's field): numpy would read
    "0.1" and true as numbers; only numbers are points."""
    with refused("points", needle):
        io.finite_points(value, "points")
    assert io.finite_points([[np.float32(0.1), np.int64(0), 0.5]], "points").shape == (1, 3)


def test_cloud_within_range_is_read(tmp_path):
    io.check_cloud_scale(cloud_with(50.0), "points")  # an outlier of a real sensor: kept


@pytest.mark.parametrize("block", [1e30, 3e38, 1e300, 5000.0])
def test_depth_beyond_range_is_no_reading(tmp_path, block):
    """As NaN, inf and negative depth already are: 0, never a value squared into inf later."""
    raw = io.read_depth_file(FIXTURE / "depth.png").astype(np.float64) / 1000.0
    readings = np.count_nonzero(raw[50:]) + np.count_nonzero(raw[:50, 50:])
    raw[:50, :50] = block
    with np.errstate(over="ignore"):
        as_float32 = raw.astype(np.float32)
    for a in (raw, as_float32):
        d = io.decode_float_depth(a, "depth.npy")
        assert d.dtype == np.float32 and np.all(d[:50, :50] == 0) and np.all(np.isfinite(d))
        assert d.max() <= io.MAX_RANGE_M and np.count_nonzero(d) == readings  # the rest as it was
    scene = tmp_path / "s"
    shutil.copytree(FIXTURE, scene)
    (scene / "depth.png").unlink()
    np.save(scene / "depth.npy", as_float32)
    frame = io.read_scene(scene)
    assert np.all(frame.depth_m[:50, :50] == 0) and frame.depth_m.max() <= io.MAX_RANGE_M


def test_sixteen_bit_depth_beyond_range_is_no_reading_too():
    raw = io.read_depth_file(FIXTURE / "depth.png").copy()
    raw[:10, :10] = 65535
    d = io.decode_depth(raw, 1000.0, "depth.png")  # millimetres: 65.5 m, within range, kept
    assert np.allclose(d[:10, :10], 65.535)
    d = io.decode_depth(raw, 50.0, "depth.png")  # 2 cm units: 1310.7 m, beyond any camera
    assert np.all(d[:10, :10] == 0)


# ---- 6. training checkpoints ----------------------------------------------------------------

def seg_checkpoint(tmp_path: Path, **changes) -> Path:
    """A checkpoint as train-seg writes it (a tiny network), with `changes` (None: field removed)."""
    import torch

    from mrgpd.segmentation.maskrcnn import arch_from_config, build_maskrcnn
    from mrgpd.segmentation.train import CHECKPOINT_FORMAT, TrainOptions
    from test_segmentation import tiny_cfg

    cfg = tiny_cfg()
    arch = arch_from_config(cfg.segmentation)
    model = build_maskrcnn(3, cfg.segmentation, arch)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad])
    ck = {"format": CHECKPOINT_FORMAT, "model": model.state_dict(), "optimizer": opt.state_dict(), "step": 5,
          "class_names": ["box", "mug"], "arch": arch, "last_val": None, "torch_rng": torch.get_rng_state(),
          "options": dataclasses.asdict(TrainOptions(steps=10))}
    for k, v in changes.items():
        if v is None:
            ck.pop(k)
        else:
            ck[k] = v
    p = tmp_path / "last.pt"
    torch.save(ck, p)
    return p


BAD_SEG_FIELDS = {
    "step": [-1, 10 ** 12, "5", True, 5.0, 11],   # 11: past the run's own final step (options.steps 10)
    "class_names": [[], [1, 2], ["box", "box"], "box", [""]],
    "arch": [{"kind": "oracle"}, {"backbone_width": 10 ** 6}, {"norm": 3}, ["norm"]],
    "model": [{"a": 1}, {}, "weights"],
    "optimizer": ["adam", {"state": []}],
    "torch_rng": ["seed", [1, 2, 3]],
    "last_val": [5, "good"],
    "options": [{"steps": "many"}, {"steps": 2}, "x"],
}


def test_bad_segmentation_checkpoint_fields_are_refused(tmp_path):
    from mrgpd.segmentation.train import load_checkpoint

    assert load_checkpoint(seg_checkpoint(tmp_path))["step"] == 5
    for field, values in BAD_SEG_FIELDS.items():
        for value in values:
            p = seg_checkpoint(tmp_path, **{field: value})
            needle = "'step'" if field == "options" else f"'{field}'"
            with refused(str(p), needle):
                load_checkpoint(p)
    for field in ("model", "class_names", "arch", "step"):
        p = seg_checkpoint(tmp_path, **{field: None})
        with refused(str(p), f"'{field}'"):
            load_checkpoint(p)


def test_bad_segmentation_checkpoint_through_train_seg_is_one_line(tmp_path, capsys):
    p = seg_checkpoint(tmp_path, step=10 ** 12)
    line = one_line_exit_2(capsys, "train-seg", "--resume", p, "--steps", "0", "--out", tmp_path / "run")
    assert str(p) in line and "'step'" in line
    p = seg_checkpoint(tmp_path, class_names=None)
    line = one_line_exit_2(capsys, "train-seg", "--resume", p, "--steps", "0", "--out", tmp_path / "run")
    assert "'class_names'" in line


def test_segmentation_checkpoint_optimizer_that_does_not_fit(tmp_path):
    import torch

    from mrgpd.segmentation.train import TrainOptions, _model_and_optimizer, load_checkpoint
    from test_segmentation import tiny_cfg

    p = seg_checkpoint(tmp_path, optimizer={"state": {}, "param_groups": []})
    ck = load_checkpoint(p)
    with refused(str(p), "'optimizer'", seconds=5.0):
        _model_and_optimizer(TrainOptions(resume=str(p), steps=10), tiny_cfg(), ck, False, ck["class_names"],
                             ck["arch"], torch.device("cpu"))


def test_bad_weights_file_step_is_refused(tmp_path):
    import torch

    from mrgpd.segmentation.maskrcnn import WEIGHTS_FORMAT, arch_from_config
    from mrgpd.segmentation.train import load_checkpoint
    from test_segmentation import tiny_cfg

    arch = arch_from_config(tiny_cfg().segmentation)
    for extra, needle in (({"step": -4}, "'step'"), ("x", "'extra'")):
        p = tmp_path / "w.pt"
        torch.save({"format": WEIGHTS_FORMAT, "state_dict": {"a": torch.zeros(1)}, "class_names": ["box"],
                    "arch": arch, "extra": extra}, p)
        with refused(str(p), needle):
            load_checkpoint(p)


def scorer_checkpoint(tmp_path: Path, **changes) -> Path:
    import torch

    from mrgpd.scoring.cnn import LeNetScorerNet

    net = LeNetScorerNet(3, 60)
    opt = torch.optim.AdamW(net.parameters())
    ck = {"model": net.state_dict(), "optimizer": opt.state_dict(), "epoch": 2,
          "best": {"epoch": 2, "val": {"accuracy": 0.5}, "test": {"accuracy": 0.4, "auc": 0.6}},
          "history": [{"epoch": 1}, {"epoch": 2}], "channels": 3, "image_size": 60}
    ck.update(changes)
    p = tmp_path / "last.ckpt"
    torch.save(ck, p)
    return p


BAD_SCORER_FIELDS = {
    "epoch": [-1, 10 ** 9, "2", True, 2.0, 3],   # 3: more epochs than the history holds
    "history": ["x", [1, 2], [{}]],
    "best": ["x", {"epoch": 7}, {"val": {"accuracy": "high"}}, {"test": [0.4]}],
    "model": [{"w": 1}, {}],
    "optimizer": [None, {"state": {}}],
    "channels": [0, "3", True],
    "image_size": [10 ** 6, -60],
}


def test_bad_scorer_checkpoint_fields_are_refused(tmp_path):
    from mrgpd.scoring.train import load_checkpoint

    assert load_checkpoint(scorer_checkpoint(tmp_path))["epoch"] == 2
    for field, values in BAD_SCORER_FIELDS.items():
        for value in values:
            p = scorer_checkpoint(tmp_path, **{field: value})
            needle = "'history'" if field == "epoch" and value == 3 else f"'{field}'"
            with refused(str(p), needle):
                load_checkpoint(p)


def test_scorer_checkpoint_of_another_network_is_refused(tmp_path):
    import torch

    from mrgpd.scoring.cnn import LeNetScorerNet
    from mrgpd.scoring.train import _resume

    other = LeNetScorerNet(15, 60)
    p = scorer_checkpoint(tmp_path, model=other.state_dict())  # says 3 channels, holds a 15-channel net
    net = LeNetScorerNet(3, 60)
    with refused(str(p), "'model'"):
        _resume(p, net, torch.optim.AdamW(net.parameters()), 3, 60)
    p = scorer_checkpoint(tmp_path, optimizer={"state": {}, "param_groups": []})
    with refused(str(p), "'optimizer'"):
        _resume(p, net, torch.optim.AdamW(net.parameters()), 3, 60)


def test_pcd_binary_header_counts(tmp_path):
    """Binary PCD: a POINTS past the data is refused, a right one read."""
    body = struct.pack("<9f", 0, 0, 0.5, 0.1, 0, 0.5, 0, 0.1, 0.5)
    head = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS {}\nDATA binary\n"
    assert len(io.read_cloud(pcd(tmp_path, head.format(3), body))[0]) == 3
    p = pcd(tmp_path, head.format(-3), body)
    with refused(str(p), "negative"):
        io.read_cloud(p)
