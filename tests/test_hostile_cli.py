"""Hostile but fair input to the CLI and the Python API (issue 18): every case a one-line error
naming the culprit (exit 2 via InputError), nothing accepted silently, no runaway, no code run
from a data file. Fuzzed parts use hypothesis; the sim-trials kill test is marked slow."""
from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mrgpd import io
from mrgpd.cli import main
from mrgpd.config import load_config
from mrgpd.errors import InputError
from mrgpd.eval.trials import without_wall_clock
from mrgpd.geometry import rigid_transform

FIXTURE = Path(__file__).parent / "fixtures" / "scene_packed"
ROOT = Path(__file__).resolve().parent.parent
FAST = ["--set", "scoring.kind=antipodal", "--set", "candidates.num_samples=60", "--set", "runtime.threads=1"]


def cli(capsys, *argv) -> tuple[int, str]:
    """Run `mrgpd ARGV` in-process; (exit status, stderr)."""
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    return rc, err


def assert_one_line_error(rc: int, err: str, *needles: str) -> None:
    assert rc == 2, err
    lines = [line for line in err.splitlines() if line.strip() and "it/s]" not in line and "%|" not in line]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], lines[0]


def scene_copy(tmp_path: Path, name: str = "s") -> Path:
    dst = tmp_path / name
    shutil.copytree(FIXTURE, dst)
    return dst


def edit_camera(scene: Path, **fields) -> None:
    cam = json.loads((scene / "camera.json").read_text())
    cam.update(fields)
    (scene / "camera.json").write_text(json.dumps(cam))


def png_header_only(width: int, height: int, bit_depth: int = 16, colour_type: int = 0) -> bytes:
    """A PNG signature and IHDR chunk claiming width x height pixels, with one tiny IDAT: what a
    zero-filled 20000x15000 image looks like before it is decoded."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))  # noqa: E731
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 1024)) + chunk(b"IEND", b"")


# ---- 1. no code from data files --------------------------------------------------------------
class _RunsCode:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _crafted_checkpoint(path: Path, marker: Path) -> Path:
    import torch

    torch.save({"model": {}, "optimizer": {}, "epoch": 0, "best": {}, "history": [], "channels": 3,
                "image_size": 60, "payload": _RunsCode(marker)}, path)
    return path


def test_scorer_checkpoint_with_code_is_refused_and_never_runs(tmp_path, capsys):
    marker = tmp_path / "pwned"
    ckpt = _crafted_checkpoint(tmp_path / "last.ckpt", marker)
    data = tmp_path / "data"
    data.mkdir()
    rng = np.random.default_rng(0)
    n = 40
    np.savez(data / "shard_00000.npz", images=rng.integers(0, 255, (n, 3, 60, 60), dtype=np.uint8),
             labels=rng.integers(0, 2, n).astype(np.uint8), scene=np.arange(n) % 10)
    rc, err = cli(capsys, "train-scorer", "--data", data, "--resume", ckpt, "--epochs", 1,
                  "--out", tmp_path / "run", "--weights-out", tmp_path / "w.pt", "--set", "descriptors.channels=3")
    assert_one_line_error(rc, err, "last.ckpt", "not an mrgpd scorer checkpoint")
    assert not marker.exists()


@pytest.mark.parametrize("loader", ["scorer", "segmenter", "grasps"])
def test_every_weights_loader_refuses_code(tmp_path, loader):
    import torch

    marker = tmp_path / "pwned"
    path = tmp_path / "w.pt"
    if loader == "grasps":  # an .npz holding a pickled object array
        np.savez(path.with_suffix(".npz"), poses=np.array([_RunsCode(marker)], dtype=object), widths=np.zeros(1))
        from mrgpd.types import GraspSet

        with pytest.raises((InputError, ValueError)):
            GraspSet.load_npz(path.with_suffix(".npz"))
    else:
        torch.save({"format": "mrgpd-scorer-1", "payload": _RunsCode(marker)}, path)
        if loader == "scorer":
            from mrgpd.scoring.cnn import load_net
            with pytest.raises(InputError, match="w.pt"):
                load_net(path)
        else:
            from mrgpd.segmentation.maskrcnn import load_weights
            with pytest.raises(InputError, match="w.pt"):
                load_weights(path)
    assert not marker.exists()


def test_real_scorer_checkpoint_still_resumes(tmp_path):
    """weights_only=True reads what train_scorer writes (tensors, dicts, lists, floats)."""
    import torch

    from mrgpd.scoring.cnn import LeNetScorerNet
    from mrgpd.scoring.train import load_checkpoint

    net = LeNetScorerNet(3, 60)
    opt = torch.optim.AdamW(net.parameters())
    net(torch.zeros(2, 3, 60, 60)).sum().backward()
    opt.step()
    torch.save({"model": net.state_dict(), "optimizer": opt.state_dict(), "epoch": 1,
                "best": {"val": {"accuracy": 0.5}}, "history": [{"epoch": 1, "lr": 1e-3}], "channels": 3,
                "image_size": 60}, tmp_path / "last.ckpt")
    ck = load_checkpoint(tmp_path / "last.ckpt")
    assert ck["epoch"] == 1 and set(ck["model"]) == set(net.state_dict())


# ---- 2. one validation of numbers and matrices ----------------------------------------------
NON_RIGID = {
    "scale 1.5": np.diag([1.5, 1.5, 1.5, 1.0]),
    "shear": np.array([[1, 0.3, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]),
    "reflection": np.diag([1.0, 1.0, -1.0, 1.0]),
    "last row": np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.1, 1.0]]),
}


@pytest.mark.parametrize("value, needle", [
    ("abc", "not a 4x4 matrix"), ([[1, 0, 0], [0, 1, 0]], "4x4"), ([[True] * 4] * 4, "not a 4x4 matrix"),
    ([["1", "0", "0", "0"]] * 4, "not a 4x4 matrix"), (np.full((4, 4), np.nan), "NaN"),
    *[(m.tolist(), "not a rigid") for m in NON_RIGID.values()],
])
def test_rigid_transform_refuses(value, needle):
    with pytest.raises(InputError, match=needle):
        rigid_transform(value, "T")


@pytest.mark.parametrize("field, value, needle", [
    ("fx", True, "expected a number"), ("fx", "540", "expected a number"), ("fx", None, "expected a number"),
    ("fx", -1, "positive"), ("depth_scale", True, "expected a number"), ("depth_scale", 0, "positive"),
    ("T_world_camera", "abc", "not a 4x4"), ("T_world_camera", NON_RIGID["scale 1.5"].tolist(), "not a rigid"),
    ("T_world_camera", NON_RIGID["reflection"].tolist(), "not a rigid"),
])
def test_detect_refuses_bad_camera_json(tmp_path, capsys, field, value, needle):
    scene = scene_copy(tmp_path)
    edit_camera(scene, **{field: value})
    rc, err = cli(capsys, "detect", scene, "--json", tmp_path / "r.json", "--segmenter", "oracle", *FAST)
    assert_one_line_error(rc, err, "camera.json", field, needle)
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("matrix", list(NON_RIGID), ids=list(NON_RIGID))
def test_run_cloud_refuses_non_rigid_pose(matrix):
    from mrgpd.pipeline import GraspPipeline

    cfg = load_config(None, ["scoring.kind=antipodal"])
    pts = np.random.default_rng(0).uniform([-0.1, -0.1, 0.5], [0.1, 0.1, 0.6], (500, 3))
    with pytest.raises(InputError, match="T_world_camera: .*rigid"):
        GraspPipeline(cfg).run_cloud(pts, NON_RIGID[matrix])


def test_nan_pose_is_named_as_the_pose():
    from mrgpd.pipeline import GraspPipeline

    T = np.eye(4)
    T[0, 3] = np.nan
    with pytest.raises(InputError, match="^T_world_camera: contains NaN"):
        GraspPipeline(load_config(None, ["scoring.kind=antipodal"])).run_cloud(np.ones((10, 3)), T)


json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                      st.text(max_size=5))
json_value = st.recursive(json_leaf, lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=4), c,
                                                                                          max_size=4), max_leaves=20)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(fields=st.dictionaries(st.sampled_from(["width", "height", "fx", "fy", "cx", "cy", "depth_scale",
                                               "T_world_camera"]), json_value))
def test_fuzz_camera_json_either_valid_or_one_line_error(fields):
    cam = json.loads((FIXTURE / "camera.json").read_text())
    cam.update(fields)
    try:
        intr, scale, T = io.parse_camera(cam, "camera.json")
    except InputError as e:
        assert "\n" not in str(e) and str(e).startswith("camera.json")
        return
    assert np.isfinite([intr.fx, intr.fy, intr.cx, intr.cy, scale]).all() and scale > 0
    assert not isinstance(cam["fx"], bool) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-3)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(value=json_value)
def test_fuzz_points_either_finite_or_one_line_error(value):
    try:
        pts = io.finite_points(value, "points")
    except InputError as e:
        assert "\n" not in str(e) and str(e).startswith("points")
        return
    assert pts.ndim == 2 and pts.shape[1] == 3 and np.isfinite(pts).all() and len(pts) > 0


# ---- 3. pixel budget before decoding ---------------------------------------------------------
def test_huge_png_is_refused_from_its_header(tmp_path, capsys):
    scene = scene_copy(tmp_path)
    (scene / "depth.png").write_bytes(png_header_only(20000, 15000))
    t = time.perf_counter()
    rc, err = cli(capsys, "detect", scene, "--json", tmp_path / "r.json", "--segmenter", "oracle", *FAST)
    assert_one_line_error(rc, err, "depth.png", "20000x15000", "runtime.max_image_pixels")
    assert time.perf_counter() - t < 5.0  # refused from 26 header bytes, nothing decoded


def test_pixel_budget_is_configurable(tmp_path, capsys):
    rc, err = cli(capsys, "detect", FIXTURE, "--json", tmp_path / "r.json", "--set", "runtime.max_image_pixels=1000")
    assert_one_line_error(rc, err, "color.png", "640x480", "over the limit of 1000")


@settings(max_examples=200, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=64) | st.builds(lambda w, h, tail: png_header_only(w, h)[:33] + tail,
                                                st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1),
                                                st.binary(max_size=32)))
def test_fuzz_png_bytes_either_decode_or_one_line_error(data):
    try:
        img = io.decode_png(data, "field 'depth_png'")
    except InputError as e:
        assert "\n" not in str(e) and str(e).startswith("field 'depth_png'")
        return
    assert img.size <= 8_388_608 * 4


# ---- 4/8. files read with limits -------------------------------------------------------------
def test_camera_json_from_dev_zero_is_refused(tmp_path, capsys):
    scene = scene_copy(tmp_path)
    (scene / "camera.json").unlink()
    (scene / "camera.json").symlink_to("/dev/zero")
    rc, err = cli(capsys, "detect", scene, "--json", tmp_path / "r.json", *FAST)
    assert_one_line_error(rc, err, "camera.json", "not a regular file")


def test_symlink_loop_is_named(tmp_path, capsys):
    scene = scene_copy(tmp_path)
    (scene / "camera.json").unlink()
    (scene / "camera.json").symlink_to(scene / "camera.json")
    rc, err = cli(capsys, "detect", scene, "--json", tmp_path / "r.json", *FAST)
    assert_one_line_error(rc, err, "camera.json", "symbolic link loop")


def test_oversized_json_is_refused_unread(tmp_path):
    p = tmp_path / "objects.json"
    with open(p, "wb") as f:
        f.truncate(io.MAX_JSON_BYTES + 1)  # sparse: no disk used
    with pytest.raises(InputError, match="over the .*-byte limit"):
        io.read_json(p)


def test_deeply_nested_objects_json(tmp_path, capsys):
    scene = scene_copy(tmp_path)
    (scene / "objects.json").write_text("[" * 100000 + "]" * 100000)
    rc, err = cli(capsys, "detect", scene, "--json", tmp_path / "r.json", *FAST)
    assert_one_line_error(rc, err, "objects.json")


@pytest.mark.parametrize("command", ["record", "sim-trials"])
def test_too_many_objects_refused_at_once(tmp_path, capsys, command):
    extra = ["--out", tmp_path / "d"] if command == "record" else ["--json", tmp_path / "r.json"]
    t = time.perf_counter()
    rc, err = cli(capsys, command, "--objects", 500, *extra)
    assert_one_line_error(rc, err, "--objects 500")
    assert time.perf_counter() - t < 5.0


# ---- 7. output paths checked before work -----------------------------------------------------
@pytest.mark.parametrize("flag, value, needle", [
    ("--json", "", "empty path"), ("--json", "{tmp}", "is a folder"), ("--json", "{file}/r.json", "is a file"),
    ("--vis", "{file}/v.png", "is a file"), ("--masks", "{tmp}", "is a folder"),
])
def test_detect_output_paths_checked_first(tmp_path, capsys, flag, value, needle):
    (tmp_path / "afile").write_text("x")
    value = value.format(tmp=tmp_path, file=tmp_path / "afile")
    outputs = {"--json": tmp_path / "r.json", flag: value}
    argv = ["detect", FIXTURE, *[x for kv in outputs.items() for x in kv], *FAST]
    t = time.perf_counter()
    rc, err = cli(capsys, *argv)
    assert_one_line_error(rc, err, flag, needle)
    assert time.perf_counter() - t < 5.0  # before any model loads


def test_unwritable_output_folder(tmp_path, capsys):
    # /sys takes no new files even from root (for whom os.access says yes); a folder without
    # write permission stops everyone else.
    folders = [Path("/sys")]
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        folders.append(ro)
    for folder in folders:
        rc, err = cli(capsys, "detect", FIXTURE, "--json", folder / "r.json", *FAST)
        assert_one_line_error(rc, err, "--json", "permission denied")


def test_failed_image_write_is_an_error(tmp_path):
    from mrgpd import vis

    with pytest.raises(InputError, match="could not write"):
        vis.save_rgb(tmp_path / "picture.notanimage", np.zeros((4, 4, 3), np.uint8))


@pytest.mark.parametrize("command, argv", [
    ("sim-trials", ["--json", ""]), ("evaluate", [str(FIXTURE), "--json", "{tmp}"]),
    ("record", ["--out", "{file}"]), ("bench", ["grasp-stage", "--cloud", "x.pcd", "--json", "{file}/b.json"]),
])
def test_other_commands_check_outputs_first(tmp_path, capsys, command, argv):
    (tmp_path / "afile").write_text("x")
    argv = [a.format(tmp=tmp_path, file=tmp_path / "afile") for a in argv]
    rc, err = cli(capsys, command, *argv)
    assert_one_line_error(rc, err)


# ---- 9. silently accepted values ---------------------------------------------------------------
@pytest.mark.parametrize("override, needle", [
    ("screening.iou_i=.nan", "screening.iou_i: must be finite"), ("screening.iou_i=1.5", "fraction"),
    ("perception.voxel_size=-0.003", "perception.voxel_size: must be positive"),
    ("candidates.num_samples=-5", "candidates.num_samples: must be positive"),
    ("candidates.num_samples=0", "must be positive"), ("camera.fx=.inf", "must be finite"),
    ("perception.workspace_min=[0,0]", "3 finite numbers"), ("candidates.nope=1", "candidates: unknown key 'nope'"),
    ("=1", "KEY=VALUE"), ("candidates..num_samples=1", "KEY=VALUE"),
])
def test_set_values_validated(capsys, tmp_path, override, needle):
    rc, err = cli(capsys, "detect", FIXTURE, "--json", tmp_path / "r.json", "--set", override)
    assert_one_line_error(rc, err, f"--set {override}" if "KEY" not in needle else "--set", needle)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(key=st.sampled_from(["screening.iou_i", "perception.voxel_size", "candidates.num_samples",
                            "segmentation.score_thresh", "camera.depth_scale", "runtime.threads"]),
       raw=st.one_of(st.floats(allow_nan=True).map(repr), st.integers().map(str), st.text(max_size=6)))
def test_fuzz_set_either_valid_or_one_line_error(key, raw):
    try:
        cfg = load_config(None, [f"{key}={raw}"])
    except InputError as e:
        assert "\n" not in str(e) and str(e).startswith("--set")
        return
    section, name = key.split(".")
    v = getattr(getattr(cfg, section), name)
    assert np.isfinite(v) and v >= 0


@pytest.mark.parametrize("target", [",,", "", " , "])
def test_empty_target_refused(tmp_path, capsys, target):
    rc, err = cli(capsys, "detect", FIXTURE, "--json", tmp_path / "r.json", "--target", target, *FAST)
    assert_one_line_error(rc, err, "--target")


@pytest.mark.parametrize("scale, needle", [(1000.0, "millimetres"), (np.nan, "NaN")])
def test_cloud_units_and_nan_checked(tmp_path, capsys, scale, needle):
    pts = np.random.default_rng(0).uniform([-0.15, -0.1, 0.5], [0.15, 0.1, 0.7], (2000, 3)) * scale
    path = io.write_cloud(tmp_path / "c.pcd", pts)
    rc, err = cli(capsys, "detect", path, "--json", tmp_path / "r.json", *FAST)
    assert_one_line_error(rc, err, "c.pcd", needle)


# ---- 6. evaluate: one unreadable scene is skipped, not the end of the run --------------------
def test_evaluate_skips_unreadable_scene(tmp_path, capsys):
    data = tmp_path / "data"
    scene_copy(data, "scene_00000")
    bad = scene_copy(data, "scene_00001")
    (bad / "depth.png").write_bytes(b"not a png")
    out = tmp_path / "e.json"
    rc = main(["evaluate", str(data), "--json", str(out), "--segmenter", "oracle", "--segmentation-only"])
    err = capsys.readouterr().err
    assert rc == 3 and "skipped" in err and "scene_00001" in err and "Traceback" not in err
    doc = json.loads(out.read_text())
    assert doc["scenes"] == 1 and [s["scene"] for s in doc["skipped_scenes"]] == [str(bad)]
    assert "depth.png: not a PNG image" in doc["skipped_scenes"][0]["error"]
    assert doc["scenes_with_ground_truth"] == {"instance_masks": 1, "object_poses": 1}


# ---- 5. killed sim-trials runs ---------------------------------------------------------------
def test_attempts_log_append_and_resume(tmp_path):
    """A torn last write (the process killed mid-write) loses that round only; finish() sorts."""
    from mrgpd.eval.trials import AttemptsLog

    path = tmp_path / "r.attempts.jsonl"
    log = AttemptsLog(path, resume=False)
    log.append_round(2, [{"round": 2, "attempt": 0}, {"round": 2, "attempt": 1}])
    log.append_round(0, [{"round": 0, "attempt": 0}])
    log.close()
    assert len(path.read_text().splitlines()) == 3  # on disk before any summary
    with open(path, "ab") as f:  # round 1 torn half way through its second line
        f.write(b'{"round": 1, "attempt": 0}\n{"round": 1, "att')
    log = AttemptsLog(path, resume=True)
    assert sorted(log.rounds) == [(None, 0), (None, 2)]  # (base seed: none given, round)
    log.append_round(1, [{"round": 1, "attempt": 0}])
    assert [(r["round"], r["attempt"]) for r in log.finish()] == [(0, 0), (1, 0), (2, 0), (2, 1)]
    assert [json.loads(x)["round"] for x in path.read_text().splitlines()] == [0, 1, 2, 2]
    assert AttemptsLog(path, resume=False).rounds == {} and path.read_text() == ""


def test_output_lock_refuses_a_second_writer(tmp_path):
    from mrgpd.commands.common import OutputLock

    with OutputLock(tmp_path / "r.json", "--json"):
        with pytest.raises(InputError, match=f"another run \\(pid {os.getpid()}\\) is writing"):
            with OutputLock(tmp_path / "r.json", "--json"):
                pass
    with OutputLock(tmp_path / "r.json", "--json"):  # released
        pass
    assert not (tmp_path / "r.lock").exists()


def test_sim_trials_refuses_second_run_on_one_output(tmp_path, capsys):
    code = ("import sys, time; sys.path.insert(0, %r); from mrgpd.commands.common import OutputLock; "
            "l = OutputLock(%r, '--json').__enter__(); print('locked', flush=True); time.sleep(60)"
            % (str(ROOT), str(tmp_path / "r.json")))
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        rc, err = cli(capsys, "sim-trials", "--json", tmp_path / "r.json", "--rounds", 1)
        assert_one_line_error(rc, err, "another run", f"pid {holder.pid}")
    finally:
        holder.kill()
        holder.wait()


def test_sim_trials_refuses_to_overwrite_an_unfinished_run(tmp_path, capsys):
    (tmp_path / "r.attempts.jsonl").write_text('{"round": 0, "seed": 1}\n')
    rc, err = cli(capsys, "sim-trials", "--json", tmp_path / "r.json", "--rounds", 1)
    assert_one_line_error(rc, err, "unfinished run", "--resume")


def _attempts(path: Path) -> list[dict]:
    recs = [json.loads(x) for x in path.read_text().splitlines()]
    return [without_wall_clock(r) for r in recs]


def _descendants(pid: int) -> list[int]:
    import psutil

    try:
        return [c.pid for c in psutil.Process(pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def _alive(pids) -> list[int]:
    import psutil

    return [p for p in pids if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]


def _start(out: Path, workers: int, *extra) -> subprocess.Popen:
    argv = [sys.executable, "-m", "mrgpd.cli", "sim-trials", "--scene-type", "packed", "--objects", "2",
            "--rounds", "3", "--seed", "7", "--segmenter", "oracle", "--workers", str(workers), "--json", str(out),
            "--set", "runtime.threads=1", "--set", "scoring.kind=antipodal", "--set", "candidates.num_samples=60",
            "--set", "candidates.min_samples_per_object=30", *extra]
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    return subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _wait_for_rounds(proc: subprocess.Popen, attempts: Path, rounds: int, timeout: float = 300) -> list[int]:
    """Wait until `rounds` rounds are on disk; return the run's worker pids seen meanwhile."""
    t0, seen = time.time(), set()
    while time.time() - t0 < timeout:
        seen.update(_descendants(proc.pid))
        if attempts.exists() and len({json.loads(x)["round"] for x in attempts.read_text().splitlines()}) >= rounds:
            return sorted(seen)
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.2)
    raise AssertionError("no round finished in time")


@pytest.mark.slow
def test_sim_trials_killed_keeps_rounds_and_resumes(tmp_path):
    """SIGKILL (2 workers), then SIGINT of a resumed run: every finished round stays on disk, no
    worker outlives its driver, and --resume ends with the attempts of an uninterrupted run."""
    out = tmp_path / "r.json"
    attempts = out.with_name("r.attempts.jsonl")
    proc = _start(out, 2)
    workers = _wait_for_rounds(proc, attempts, 1)
    assert workers, "the pool's workers were not seen"
    proc.kill()
    proc.wait()
    kept = _attempts(attempts)
    assert kept and not out.exists()
    deadline = time.time() + 10
    while _alive(workers) and time.time() < deadline:
        time.sleep(0.2)
    assert not _alive(workers), "workers outlived a SIGKILLed driver"

    proc = _start(out, 1, "--resume")
    _wait_for_rounds(proc, attempts, len({r["round"] for r in kept}) + 1)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    assert "Traceback" not in proc.stderr.read()
    after_int = _attempts(attempts)
    assert all(r in after_int for r in kept) and len(after_int) > len(kept)
    assert not _descendants(proc.pid)

    proc = _start(out, 1, "--resume")
    assert proc.wait(timeout=600) == 0, proc.stderr.read()
    resumed = _attempts(attempts)
    summary = json.loads(out.read_text())
    assert summary["rounds"] == 3 and not out.with_name("r.lock").exists()

    ref = tmp_path / "ref.json"
    proc = _start(ref, 1)
    assert proc.wait(timeout=600) == 0, proc.stderr.read()
    assert resumed == _attempts(ref.with_name("ref.attempts.jsonl"))


# ---- 10. masks of added clusters are filled, not one pixel per voxel --------------------------
def test_added_cluster_mask_is_filled_not_dotted():
    from mrgpd.config import Config
    from mrgpd.segmentation.geometric import add_unexplained_clusters
    from mrgpd.types import InstanceMasks, ObjectCloud

    # Seen from straight above at 1 px per mm: a table and a 5 cm box top, one point per 5 mm voxel.
    g = np.arange(-0.15, 0.15, 0.005)
    x, y = [a.ravel() for a in np.meshgrid(g, g)]
    top = (np.abs(x) < 0.025) & (np.abs(y) < 0.025)
    pts = np.c_[x, y, np.where(top, 0.05, 0.0)]
    pix = np.round((y + 0.15) / 0.001).astype(np.int64) * 300 + np.round((x + 0.15) / 0.001).astype(np.int64)
    scene = ObjectCloud(0, "scene", pts, None, pix)
    cfg = Config()
    out = add_unexplained_clusters(InstanceMasks.empty(300, 300), scene, cfg.segmentation,
                                   cfg.perception.table_distance, (300, 300))
    assert len(out) == 1
    box = np.zeros((300, 300), bool)
    box[pix[top].min() // 300: pix[top].max() // 300 + 1, pix[top].min() % 300: pix[top].max() % 300 + 1] = True
    m = out.masks[0]
    assert (m & box).sum() > 0.97 * box.sum()  # filled (a 3x3 dilation of the voxel pixels: 37 %)
    assert (m & ~box).sum() < 0.15 * box.sum()


def test_record_resume_keeps_complete_scenes_and_redoes_partial_ones(tmp_path, capsys):
    out = tmp_path / "ds"
    argv = ["record", "--out", out, "--scenes", 2, "--scene-type", "packed", "--objects", 2, "--seed", 3,
            "--split", "train"]
    assert cli(capsys, *argv)[0] == 0
    first, second = (out / "scene_00000"), (out / "scene_00001")
    depth = second.joinpath("depth.png").read_bytes()
    mtime = first.joinpath("sim.json").stat().st_mtime_ns
    shutil.rmtree(second)  # killed while writing scene 1: only its partial folder is left
    (out / ".scene_00001.partial").mkdir()
    (out / ".scene_00001.partial" / "camera.json").write_text("{")
    assert [p.name for p in io.list_scenes(out)] == ["scene_00000"]
    assert cli(capsys, *argv, "--resume")[0] == 0
    assert first.joinpath("sim.json").stat().st_mtime_ns == mtime  # kept, not re-rendered
    assert second.joinpath("depth.png").read_bytes() == depth and not (out / ".scene_00001.partial").exists()
    rc, err = cli(capsys, *[a if a != 3 else 4 for a in argv], "--resume")
    assert_one_line_error(rc, err, "scene_00000", "other settings")
