"""sim-trials on Ray: the same attempts records as the local backend for the same seed."""
from __future__ import annotations

import json

import pytest

from mrgpd.cli import main
from mrgpd.eval.trials import without_wall_clock

FAST = ["segmentation.kind=oracle", "scoring.kind=antipodal", "candidates.num_samples=120"]


def _records(path) -> list[dict]:
    rows = [without_wall_clock(json.loads(line)) for line in path.read_text().splitlines()]
    return sorted(rows, key=lambda r: (r["round"], r["attempt"] if r["attempt"] is not None else -1))


def _trials(out, *extra) -> list[str]:
    args = ["sim-trials", "--scene-type", "packed", "--objects", "2", "--rounds", "2", "--seed", "3",
            "--json", str(out), "--segmenter", "oracle", *extra]
    for s in FAST:
        args += ["--set", s]
    return args


def test_address_needs_the_ray_backend(tmp_path, capsys):
    assert main(_trials(tmp_path / "t.json", "--address", "auto")) == 2
    assert "--address: only with --backend ray" in capsys.readouterr().err


@pytest.mark.slow
def test_ray_backend_matches_local(tmp_path):
    import ray  # noqa: F401  (the dev extra installs it: a missing Ray fails here)
    local, on_ray = tmp_path / "local.json", tmp_path / "ray.json"
    assert main(_trials(local, "--workers", "1")) == 0
    # A private local Ray of 2 CPUs: 2 actors of one thread each.
    assert main(_trials(on_ray, "--backend", "ray", "--workers", "2", "--set", "runtime.threads=2")) == 0
    a = _records(local.with_name("local.attempts.jsonl"))
    b = _records(on_ray.with_name("ray.attempts.jsonl"))
    assert len(a) >= 2 and {r["round"] for r in a} == {0, 1}
    assert [json.dumps(r, sort_keys=True) for r in a] == [json.dumps(r, sort_keys=True) for r in b]
    sa, sb = json.loads(local.read_text()), json.loads(on_ray.read_text())
    for k in ("attempts", "successes", "objects_total", "objects_cleared", "outcomes"):
        assert sa[k] == sb[k]


@pytest.mark.slow
def test_gen_grasp_data_on_ray_matches_local(tmp_path):
    import ray  # noqa: F401  (the dev extra installs it: a missing Ray fails here)
    import numpy as np

    from mrgpd.scoring.dataset import load_shards

    def gen(out, *extra):
        assert main(["gen-grasp-data", "--out", str(out), "--scenes", "2", "--samples", "20", "--per-class", "4",
                     "--max-candidates", "60", "--execute", "0", *extra]) == 0
        d = load_shards(out, "registered")
        order = np.argsort(d["scene"], kind="stable")  # scenes arrive unordered; within one, in order
        return {k: v[order] for k, v in d.items() if isinstance(v, np.ndarray)}

    a = gen(tmp_path / "local")
    b = gen(tmp_path / "ray", "--backend", "ray", "--workers", "2")
    assert len(a["labels"]) > 0 and set(a) == set(b)
    for k in a:
        assert np.array_equal(a[k], b[k]), k


@pytest.mark.slow
def test_record_on_ray_matches_local(tmp_path):
    import ray  # noqa: F401  (the dev extra installs it: a missing Ray fails here)
    common = ["--scenes", "3", "--scene-type", "pile", "--objects", "3", "--seed", "5"]
    assert main(["record", "--out", str(tmp_path / "local"), *common]) == 0
    assert main(["record", "--out", str(tmp_path / "ray"), *common, "--backend", "ray", "--workers", "2"]) == 0
    files = sorted(p.relative_to(tmp_path / "local") for p in (tmp_path / "local").rglob("*") if p.is_file())
    assert len(files) >= 3 * 5
    assert files == sorted(p.relative_to(tmp_path / "ray") for p in (tmp_path / "ray").rglob("*") if p.is_file())
    for f in files:  # each scene from whichever actor took it, on a World that held other scenes or none
        assert (tmp_path / "local" / f).read_bytes() == (tmp_path / "ray" / f).read_bytes(), f


@pytest.mark.parametrize("address, message", [("127.0.0.1:1", "no Ray head answers there"),
                                              ("nonsense", "expected auto, HOST:PORT")])
def test_an_unreachable_ray_address_is_a_one_line_error(tmp_path, capsys, address, message):
    import ray  # noqa: F401  (the dev extra installs it: a missing Ray fails here)
    assert main(_trials(tmp_path / "t.json", "--backend", "ray", "--address", address)) == 2
    err = capsys.readouterr().err
    assert message in err and not (tmp_path / "t.json").exists()
