"""Hostile files, round two (issue 33): what is read is a bounded regular file (no FIFO, device,
folder, nor a mesh outside its dataset), YAML is read without aliases and within a node budget,
what is written replaces a regular file only (never through a symbolic link, onto a device or a
FIFO, nor a lock file's target). Each case is a one-line InputError, found before any work; the
cases that hung or ran out of memory before run under an alarm, so a regression fails, not hangs."""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import time
from pathlib import Path

import pytest

from mrgpd import io
from mrgpd.cli import main
from mrgpd.config import load_config
from mrgpd.errors import InputError
from test_hostile_cli import assert_one_line_error, scene_copy

FIXTURE = Path(__file__).parent / "fixtures" / "scene_packed"
GENERIC_GRIPPER = Path(__file__).resolve().parent.parent / "configs" / "gripper" / "generic.yaml"
FAST = ["--set", "scoring.kind=antipodal", "--set", "candidates.num_samples=60", "--set", "runtime.threads=1"]


class Hung(Exception):
    pass


@contextlib.contextmanager
def deadline(seconds: int):
    """Fail (raise Hung) when the block runs over `seconds`: a read of a FIFO that waits for a
    writer, or a walk of an expanded alias bomb, ends the test instead of the test run."""
    def on_alarm(signum, frame):
        raise Hung(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def refused_quickly(call, *needles: str, seconds: float = 1.0) -> str:
    """`call()` raises a one-line InputError holding `needles`, within `seconds`."""
    t = time.perf_counter()
    with deadline(10), pytest.raises(InputError) as e:
        call()
    msg = str(e.value)
    assert time.perf_counter() - t < seconds, msg
    assert "\n" not in msg, msg
    for n in needles:
        assert n in msg, msg
    return msg


def cli(capsys, *argv) -> tuple[int, str]:
    with deadline(120):
        rc = main([str(a) for a in argv])
    return rc, capsys.readouterr().err


def billion_laughs(key: str = "fx_range") -> str:
    """Nine levels of nine aliases: 9^9 (387 million) strings when expanded, 700 bytes as text."""
    inner = '["lol","lol","lol","lol","lol","lol","lol","lol","lol"]'
    for level in "abcdefgh":
        inner = f"&{level} {inner}"
        inner = "[" + ",".join([inner] + [f"*{level}"] * 8) + "]"
    return f"render:\n  {key}: {inner}\n"


# ---- 1. nothing written through a symbolic link or onto a device -----------------------------
def test_symlinked_lock_of_sim_trials_leaves_its_target(tmp_path, capsys):
    victim = tmp_path / "precious.txt"
    victim.write_text("my notes\n")
    (tmp_path / "r.lock").symlink_to(victim)
    rc, err = cli(capsys, "sim-trials", "--json", tmp_path / "r.json", "--rounds", 1)
    assert_one_line_error(rc, err, "r.lock", "symbolic link")
    assert victim.read_text() == "my notes\n" and (tmp_path / "r.lock").is_symlink()


def test_symlinked_lock_of_record_leaves_its_target(tmp_path, capsys):
    victim = tmp_path / "precious.txt"
    victim.write_text("my notes\n")
    (tmp_path / "DIR.lock").symlink_to(victim)
    rc, err = cli(capsys, "record", "--out", tmp_path / "DIR", "--scenes", 0)
    assert_one_line_error(rc, err, "DIR.lock", "symbolic link")
    assert victim.read_text() == "my notes\n"


def test_lock_file_that_is_no_lock_is_kept(tmp_path):
    from mrgpd.commands.common import OutputLock

    (tmp_path / "r.lock").write_text("a user's file, not a PID\n")
    refused_quickly(lambda: OutputLock(tmp_path / "r.json", "--json").__enter__(), "r.lock", "not a lock file")
    assert (tmp_path / "r.lock").read_text() == "a user's file, not a PID\n"
    (tmp_path / "r.lock").write_text("123456\n")  # a killed run's stale lock is taken over
    with OutputLock(tmp_path / "r.json", "--json"):
        assert (tmp_path / "r.lock").read_text() == str(os.getpid())
    assert not (tmp_path / "r.lock").exists()


def test_json_onto_a_symlink_is_refused_first(tmp_path, capsys):
    victim = tmp_path / "precious.json"
    victim.write_text('{"mine": 1}')
    (tmp_path / "r.json").symlink_to(victim)
    t = time.perf_counter()
    rc, err = cli(capsys, "detect", FIXTURE, "--json", tmp_path / "r.json", *FAST)
    assert_one_line_error(rc, err, "--json", "symbolic link")
    assert time.perf_counter() - t < 5.0  # before any model loads
    assert (tmp_path / "r.json").is_symlink() and victim.read_text() == '{"mine": 1}'


def test_json_onto_a_fifo_is_refused_first(tmp_path, capsys):
    fifo = tmp_path / "r.json"
    os.mkfifo(fifo)
    rc, err = cli(capsys, "detect", FIXTURE, "--json", fifo, *FAST)
    assert_one_line_error(rc, err, "--json", "not a regular file")
    assert fifo.is_fifo()


def test_atomic_write_replaces_a_regular_file_only(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("keep")
    (tmp_path / "link").symlink_to(victim)
    refused_quickly(lambda: io.atomic_write_bytes(tmp_path / "link", b"x"), "symbolic link")
    refused_quickly(lambda: io.atomic_write_bytes(Path("/dev/null"), b"x"), "not a regular file")
    assert victim.read_text() == "keep" and Path("/dev/null").is_char_device()
    io.atomic_write_bytes(victim, b"new")
    assert victim.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["link", "victim"]


# ---- 2. inputs that are FIFOs or /dev/zero; YAML alias bombs ---------------------------------
def _fifo(tmp_path: Path, name: str) -> Path:
    p = tmp_path / name
    os.mkfifo(p)
    return p


def _zero(tmp_path: Path, name: str) -> Path:
    p = tmp_path / name
    p.symlink_to("/dev/zero")
    return p


@pytest.mark.parametrize("make", [_fifo, _zero], ids=["fifo", "dev-zero"])
def test_gripper_and_config_files_that_are_no_files(tmp_path, make):
    from mrgpd.gripper import GripperGeometry

    gripper = make(tmp_path, "hand.yaml")
    refused_quickly(lambda: GripperGeometry.load(gripper), "hand.yaml", "not a regular file")
    config = make(tmp_path, "c.yaml")
    refused_quickly(lambda: load_config(config), "c.yaml", "not a regular file")


@pytest.mark.parametrize("make", [_fifo, _zero], ids=["fifo", "dev-zero"])
def test_sim_trials_resume_files_that_are_no_files(tmp_path, make):
    from mrgpd.commands.sim_trials import _check_resume
    from mrgpd.eval.trials import AttemptsLog

    attempts = make(tmp_path, "r.attempts.jsonl")
    refused_quickly(lambda: AttemptsLog(attempts, resume=True), "r.attempts.jsonl", "not a regular file")
    params = make(tmp_path, "r.params.json")
    log = AttemptsLog(tmp_path / "ok.attempts.jsonl", resume=False)
    try:
        refused_quickly(lambda: _check_resume(params, {"config": {}}, log, 1, [0]), "r.params.json",
                        "not a regular file")
    finally:
        log.close()


def test_sim_trials_params_that_are_no_parameters(tmp_path):
    from mrgpd.commands.sim_trials import _check_resume
    from mrgpd.eval.trials import AttemptsLog

    log = AttemptsLog(tmp_path / "r.attempts.jsonl", resume=False)
    try:
        for doc in ([1, 2], {"config": 3}):
            (tmp_path / "r.params.json").write_text(json.dumps(doc))
            refused_quickly(lambda: _check_resume(tmp_path / "r.params.json", {"config": {}}, log, 1, [0]),
                            "r.params.json")
    finally:
        log.close()


def test_billion_laughs_config_file(tmp_path, capsys):
    (tmp_path / "c.yaml").write_text(billion_laughs())
    refused_quickly(lambda: load_config(tmp_path / "c.yaml"), "c.yaml", "aliases")
    rc, err = cli(capsys, "record", "--config", tmp_path / "c.yaml", "--out", tmp_path / "d", "--scenes", 0)
    assert_one_line_error(rc, err, "c.yaml", "aliases")


def test_billion_laughs_gripper_file(tmp_path):
    from mrgpd.gripper import GripperGeometry

    (tmp_path / "hand.yaml").write_text(GENERIC_GRIPPER.read_text() + billion_laughs().replace("render:\n  ", ""))
    refused_quickly(lambda: GripperGeometry.load(tmp_path / "hand.yaml"), "hand.yaml", "aliases")


def test_billion_laughs_set_value(capsys, tmp_path):
    bomb = billion_laughs().split(": ", 1)[1].strip()
    refused_quickly(lambda: load_config(None, [f"render.fx_range={bomb}"]), "--set render.fx_range", "aliases")
    rc, err = cli(capsys, "record", "--set", f"render.fx_range={bomb}", "--out", tmp_path / "d", "--scenes", 0)
    assert_one_line_error(rc, err, "--set render.fx_range", "aliases")


def test_yaml_node_budget_and_depth(tmp_path):
    from mrgpd.config import MAX_YAML_NODES

    (tmp_path / "wide.yaml").write_text("render:\n  fx_range: [" + ",".join(["1"] * (MAX_YAML_NODES + 1)) + "]\n")
    refused_quickly(lambda: load_config(tmp_path / "wide.yaml"), "wide.yaml", "YAML values", seconds=10.0)
    refused_quickly(lambda: load_config(None, ["render.fx_range=" + "[" * 5000 + "]" * 5000]), "--set", "nested")


@pytest.mark.parametrize("text, needle", [
    ("- sim\n- camera\n", "got a list"), ("just words\n", "got a str"), ("sim: [unclosed\n", "not valid YAML"),
    ("sim: !!python/object/apply:os.system ['true']\n", "not valid YAML"), ("\0\1\2", "not valid YAML"),
    ("candidates:\n  num_samples: " + "7" * 5000 + "\n", "more than"),
])
def test_config_file_that_is_not_a_mapping(tmp_path, capsys, text, needle):
    (tmp_path / "c.yaml").write_text(text)
    rc, err = cli(capsys, "record", "--config", tmp_path / "c.yaml", "--out", tmp_path / "d", "--scenes", 0)
    assert_one_line_error(rc, err, "c.yaml", needle)


@pytest.mark.parametrize("text", ["- a\n- b\n", "42\n", "name: [unclosed\n"])
def test_gripper_file_that_is_not_a_mapping(tmp_path, capsys, text):
    (tmp_path / "hand.yaml").write_text(text)
    rc, err = cli(capsys, "detect", FIXTURE, "--json", tmp_path / "r.json", "--gripper", tmp_path / "hand.yaml",
                  *FAST)
    assert_one_line_error(rc, err, "hand.yaml")


def test_set_value_with_a_huge_integer(capsys, tmp_path):
    rc, err = cli(capsys, "record", "--set", "sim.objects=" + "9" * 5000, "--out", tmp_path / "d", "--scenes", 0)
    assert_one_line_error(rc, err, "--set sim.objects", "digits")


# ---- 3. JSON integers over Python's int-string limit ------------------------------------------
def test_5000_digit_integer_in_camera_json(tmp_path, capsys):
    scene = scene_copy(tmp_path)
    cam = (scene / "camera.json").read_text()
    (scene / "camera.json").write_text(cam.replace("{", '{"width": ' + "6" * 5000 + ",", 1))
    rc, err = cli(capsys, "detect", scene, "--json", tmp_path / "r.json", *FAST)
    assert_one_line_error(rc, err, "camera.json", "digits")
    refused_quickly(lambda: io.read_json(scene / "camera.json"), "camera.json", "4300 digits")


# ---- 5. objects.json meshes stay in the dataset ------------------------------------------------
@pytest.mark.parametrize("mesh", ["../../../../../../../../etc/passwd", "/etc/passwd", "LINK"])
def test_mesh_outside_the_dataset_is_refused(tmp_path, capsys, mesh):
    data = tmp_path / "data"
    scene = scene_copy(data, "scene_00000")
    if mesh == "LINK":  # inside the dataset folder, but a link out of it
        (data / "m.obj").symlink_to("/etc/passwd")
        mesh = str(data / "m.obj")
    objects = json.loads((scene / "objects.json").read_text())
    objects[0]["mesh"] = mesh
    (scene / "objects.json").write_text(json.dumps(objects))
    refused_quickly(lambda: io.read_scene(scene), "objects.json", "objects[0]", "outside the dataset folder")
    rc, err = cli(capsys, "detect", scene, "--json", tmp_path / "r.json", *FAST)
    assert_one_line_error(rc, err, "objects.json", "outside")


def test_mesh_inside_the_dataset_is_accepted(tmp_path):
    data = tmp_path / "data"
    scene = scene_copy(data, "scene_00000")
    objects = json.loads((scene / "objects.json").read_text())
    shutil.copy(io.MESHES_DIR / objects[0]["mesh"], data / "own.obj")
    objects[0]["mesh"] = str(data / "own.obj")
    (scene / "objects.json").write_text(json.dumps(objects))
    assert io.read_scene(scene).objects[0].mesh == str(data / "own.obj")
    os.mkfifo(data / "pipe.obj")  # inside, but no file: evaluation would hang reading it
    objects[0]["mesh"] = str(data / "pipe.obj")
    (scene / "objects.json").write_text(json.dumps(objects))
    refused_quickly(lambda: io.read_scene(scene), "pipe.obj", "not a regular file")


def test_confined_read_follows_no_link_out(tmp_path):
    (tmp_path / "in.json").write_text("{}")
    (tmp_path / "out.json").symlink_to("/etc/hostname")
    assert io.read_json(tmp_path / "in.json") == {}
    assert io.read_bytes_limited(tmp_path / "in.json", 10, within=tmp_path) == b"{}"
    refused_quickly(lambda: io.read_bytes_limited(tmp_path / "out.json", 10, within=tmp_path), "outside")


# ---- 6. output names and folders checked before the work ----------------------------------------
def test_output_name_over_255_bytes(tmp_path, capsys):
    rc, err = cli(capsys, "detect", FIXTURE, "--json", tmp_path / ("x" * 300 + ".json"), *FAST)
    assert_one_line_error(rc, err, "--json", "bytes")


def test_vis3d_dir_that_is_a_file_is_refused_first(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    t = time.perf_counter()
    rc, err = cli(capsys, "sim-trials", "--json", tmp_path / "r.json", "--rounds", 1, "--vis3d-dir", tmp_path / "afile")
    assert_one_line_error(rc, err, "--vis3d-dir", "not a folder")
    assert time.perf_counter() - t < 30.0 and not (tmp_path / "r.attempts.jsonl").exists()


def test_report_inputs_that_are_fifos_or_hold_huge_integers_are_one_line(tmp_path, capsys):
    fifo = tmp_path / "r.json"
    os.mkfifo(fifo)
    with deadline(5):
        rc, err = cli(capsys, "report", fifo, "--out", tmp_path / "a.html")
    assert_one_line_error(rc, err, "r.json")
    huge = tmp_path / "h.json"
    huge.write_text('{"success_rate": ' + "9" * 5000 + "}")
    rc, err = cli(capsys, "report", huge, "--out", tmp_path / "b.html")
    assert_one_line_error(rc, err, "h.json")
    attempts = tmp_path / "t.attempts.jsonl"
    os.mkfifo(attempts)
    from mrgpd.eval.report import read_attempts
    with deadline(5), pytest.raises(InputError, match="t.attempts.jsonl"):
        read_attempts(attempts)
    assert not (tmp_path / "a.html").exists() and not (tmp_path / "b.html").exists()


# ---- 7. the rest of what we read by name and write ----------------------------------------------
@pytest.mark.parametrize("make", [_fifo, _zero], ids=["fifo", "dev-zero"])
def test_hand_collision_mesh_that_is_no_file(tmp_path, make):
    """PyBullet reads the hand's meshes by name: a FIFO would hang it, /dev/zero fill memory."""
    from mrgpd.gripper import GripperGeometry

    text = (Path(__file__).resolve().parent.parent / "configs" / "gripper" / "panda_mesh.yaml").read_text()
    make(tmp_path, "finger.obj")
    hand = tmp_path / "hand.yaml"
    hand.write_text(text.replace("pybullet_data:franka_panda/meshes/collision/finger.obj", "finger.obj"))
    refused_quickly(lambda: GripperGeometry.load(hand), "finger.obj", "collision_meshes.finger.file",
                    "not a regular file")


def test_object_set_entries_and_meshes_are_checked(tmp_path):
    from mrgpd.sim.objects import ObjectSet

    (tmp_path / "a.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    os.mkfifo(tmp_path / "fifo.obj")
    cases = {"visual: fifo.obj": ("fifo.obj", "not a regular file"),
             "visual: none.obj": ("none.obj", "not found"),
             "visual: a.obj\n        scale: -1": ("'scale'", "(0, 1000]"),
             "visual: a.obj\n        mass: '1'": ("'mass'", "'1'"),
             "visual: [a.obj]": ("instance 0", "'visual'")}
    for entry, needles in cases.items():
        (tmp_path / "set.yaml").write_text(f"classes:\n  cup:\n    instances:\n      - name: c\n        {entry}\n")
        refused_quickly(lambda: ObjectSet(tmp_path / "set.yaml"), "set.yaml", "class cup", *needles)
    (tmp_path / "set.yaml").write_text("classes:\n  cup:\n    instances:\n      - name: c\n        visual: a.obj\n")
    assert [s.name for s in ObjectSet(tmp_path / "set.yaml").instances("train")] == ["c"]


def test_images_configs_logs_and_torch_files_write_through_no_link(tmp_path):
    """--vis / --masks images, train-seg's config.yaml, the training logs and checkpoints: each
    replaces a regular file atomically or refuses a link, and leaves what the link names alone."""
    import numpy as np

    from mrgpd.torch_utils import load_file, save_atomic
    from mrgpd.vis import save_png16, save_rgb

    victim = tmp_path / "victim"
    victim.write_text("keep")
    for name in ("v.png", "m.png", "c.yaml", "log.jsonl", "w.pt"):
        (tmp_path / name).symlink_to(victim)
    rgb = np.zeros((4, 5, 3), np.uint8)
    refused_quickly(lambda: save_rgb(tmp_path / "v.png", rgb), "v.png", "symbolic link")
    refused_quickly(lambda: save_png16(tmp_path / "m.png", np.ones((4, 5), np.uint16)), "m.png", "symbolic link")
    refused_quickly(lambda: io.atomic_write_text(tmp_path / "c.yaml", "a: 1\n"), "c.yaml", "symbolic link")
    refused_quickly(lambda: io.append_text(tmp_path / "log.jsonl", "{}\n"), "log.jsonl", "symbolic link")
    refused_quickly(lambda: save_atomic({"format": "x"}, tmp_path / "w.pt"), "w.pt", "symbolic link")
    assert victim.read_text() == "keep"
    os.mkfifo(tmp_path / "fifo.jsonl")
    refused_quickly(lambda: io.append_text(tmp_path / "fifo.jsonl", "{}\n"), "fifo.jsonl")
    # Written where asked, readable back; nothing else left in the folder (no temporaries).
    save_rgb(tmp_path / "ok.png", rgb)
    save_atomic({"format": "x"}, tmp_path / "ok.pt")
    io.append_text(tmp_path / "ok.jsonl", "1\n")
    io.append_text(tmp_path / "ok.jsonl", "2\n")
    assert (tmp_path / "ok.jsonl").read_text() == "1\n2\n"
    assert load_file(tmp_path / "ok.pt", "x", "test file", "")["format"] == "x"
    assert sorted(p.name for p in tmp_path.iterdir() if not p.is_symlink()) == [
        "fifo.jsonl", "ok.jsonl", "ok.png", "ok.pt", "victim"]
    # A torch file that is a FIFO is refused, not read forever.
    os.mkfifo(tmp_path / "fifo.pt")
    refused_quickly(lambda: load_file(tmp_path / "fifo.pt", "x", "test file", ""), "fifo.pt", "not a regular file")
