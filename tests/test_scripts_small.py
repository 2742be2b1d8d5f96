"""Small scripts of scripts/: compare_attempts.py (run identity) and plot_training.py (curves)."""
from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import subprocess
import sys
from pathlib import Path
from unittest import mock

ROOT = Path(__file__).resolve().parents[1]


def run_script(name: str, *args) -> subprocess.CompletedProcess:
    """`python scripts/NAME ARGS` in this process (a subprocess would spend seconds importing):
    its exit code (argparse's SystemExit included) and what it printed."""
    spec = importlib.util.spec_from_file_location(f"script_{Path(name).stem}", ROOT / "scripts" / name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out, err = io.StringIO(), io.StringIO()
    argv = [name, *map(str, args)]
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), mock.patch.object(sys, "argv", argv):
        try:
            rc = module.main()
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else 1
    return subprocess.CompletedProcess(argv, rc, out.getvalue(), err.getvalue())


def _write(path: Path, rows: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


ROWS = [{"round": r, "attempt": a, "success": True, "planning_time_s": 1.0 + r, "stage_times_s": {"total": 0.5}}
        for r in range(2) for a in range(2)]


def test_compare_attempts_ignores_order_and_wall_clock_only(tmp_path):
    a = _write(tmp_path / "a.jsonl", ROWS)
    shuffled = [dict(r, planning_time_s=9.9, stage_times_s={"total": 7.0}) for r in reversed(ROWS)]
    b = _write(tmp_path / "b.jsonl", shuffled)
    res = run_script("compare_attempts.py", a, b)
    assert res.returncode == 0 and res.stdout.startswith("equal: 4 records, 2 rounds")
    assert run_script("compare_attempts.py", a, b, "--keep-times").returncode == 1
    other = _write(tmp_path / "c.jsonl", [dict(r, success=(r["round"], r["attempt"]) != (1, 0)) for r in ROWS])
    res = run_script("compare_attempts.py", a, other)
    assert res.returncode == 1 and "differ at record 2" in res.stdout
    assert run_script("compare_attempts.py", a, _write(tmp_path / "d.jsonl", ROWS[:3])).returncode == 1
    (tmp_path / "bad.jsonl").write_text('{"round": 0}\nnot json\n')
    res = run_script("compare_attempts.py", a, tmp_path / "bad.jsonl")
    assert res.returncode == 2 and "line 2: not JSON" in res.stderr and "Traceback" not in res.stderr


def test_plot_training_draws_the_logged_losses_and_points(tmp_path):
    log = [{"step": 0, "data": {"train_images": 4}}]
    log += [{"step": s, "loss": 2.0 / s, "loss_mask": 0.5 / s} for s in range(10, 110, 10)]
    path = _write(tmp_path / "log.jsonl", log)
    res = run_script("plot_training.py", path, "--out", tmp_path / "c.png", "--point", "50:real_recall=0.4")
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = run_script("plot_training.py", path, "--out", tmp_path / "d.png", "--point", "fifty")
    assert res.returncode == 2 and "STEP:LABEL=VALUE" in res.stderr and not (tmp_path / "d.png").exists()
    res = run_script("plot_training.py", _write(tmp_path / "e.jsonl", log[:1]), "--out", tmp_path / "e.png")
    assert res.returncode == 2 and "no logged losses" in res.stderr
    # --until: the steps up to one (none logged losses before step 10)
    assert run_script("plot_training.py", path, "--out", tmp_path / "f.png", "--until", "30").returncode == 0
    res = run_script("plot_training.py", path, "--out", tmp_path / "g.png", "--until", "5")
    assert res.returncode == 2 and "no logged losses" in res.stderr


def test_table_check_finds_the_table_and_no_hand_below_it_on_the_shipped_scene(tmp_path):
    """The shipped packed scene (table top at z = 0): its support plane is found and no chosen
    hand, at the grasp or where its approach starts, reaches below z = 0."""
    import shutil

    shutil.copytree(ROOT / "tests" / "fixtures" / "scene_packed", tmp_path / "ds" / "scene_00000")
    out = tmp_path / "t.json"
    res = run_script("table_check.py", tmp_path / "ds", "--set", "segmentation.kind=oracle",
                     "--set", "scoring.kind=antipodal", "--set", "candidates.num_samples=200", "--json", out)
    assert res.returncode == 0, res.stdout + res.stderr
    (row,) = json.loads(out.read_text())
    assert (row["scenes"], row["support_found"], row["below_table"]) == (1, 1, 0) and row["grasps"] >= 3
    assert 0.0 <= row["lowest_hand_z_m"] < 0.05  # the hands come down near the table, not into it
    res = run_script("table_check.py", tmp_path / "nothing")
    assert res.returncode == 2 and "nothing" in res.stderr
