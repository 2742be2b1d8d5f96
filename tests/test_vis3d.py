"""--vis3d: a self-contained HTML page (or a .glb) holding the scene as glTF, one gripper per grasp."""
from __future__ import annotations

import io
import json
import re
from pathlib import Path

import numpy as np
import trimesh

from mrgpd.cli import main
from mrgpd.gripper import GripperGeometry
from mrgpd.types import poses_from_json
from mrgpd.vis3d import glb_from_html, gripper_mesh

FIXTURE = Path(__file__).parent / "fixtures" / "scene_packed"
FAST = ["segmentation.kind=oracle", "scoring.kind=antipodal", "candidates.num_samples=200"]


def _detect(tmp_path, *extra):
    args = ["detect", str(FIXTURE), "--json", str(tmp_path / "d.json"), *extra]
    for s in FAST:
        args += ["--set", s]
    assert main(args) == 0
    return json.loads((tmp_path / "d.json").read_text())


def test_html_holds_the_gltf_with_one_gripper_per_grasp(tmp_path):
    doc = _detect(tmp_path, "--vis3d", str(tmp_path / "v.html"))
    text = (tmp_path / "v.html").read_text()
    # Self-contained: no script, style or image is fetched.
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", text)
    assert "<script src" not in text
    scene = trimesh.load(io.BytesIO(glb_from_html(text)), file_type="glb")
    grippers = sorted(n for n in scene.graph.nodes_geometry if n.startswith("gripper_"))
    assert len(grippers) == len(doc["grasps"]) == 4
    g = GripperGeometry.load("panda")
    poses = poses_from_json(doc["grasps"])
    for i, grasp in enumerate(doc["grasps"]):
        T, geom = scene.graph[f"gripper_{i}"]
        np.testing.assert_allclose(T, poses[i], atol=1e-6)  # placed at its grasp pose
        expected = gripper_mesh(g, grasp["width"]).bounds
        np.testing.assert_allclose(scene.geometry[geom].bounds, expected, atol=1e-6)  # at its width
    # Each object's points in its own node, and the table and the workspace.
    objects = [n for n in scene.graph.nodes_geometry if n.startswith("object_")]
    assert len(objects) == len(doc["objects"])
    assert {"table", "workspace", "cloud"} <= set(scene.graph.nodes_geometry)
    n_points = {o["instance_id"]: o["num_points"] for o in doc["objects"]}
    for name in objects:
        iid = int(name.split("_")[1])
        assert len(scene.geometry[scene.graph[name][1]].vertices) == n_points[iid]
    # The better grasp is the greener.
    scores = np.array([x["score"] for x in doc["grasps"]])
    green = [scene.geometry[scene.graph[f"gripper_{i}"][1]].visual.vertex_colors[0, 1] for i in range(4)]
    assert green[int(np.argmax(scores))] >= max(green) and green[int(np.argmin(scores))] <= min(green)


def test_glb_output_and_bad_suffix(tmp_path, capsys):
    doc = _detect(tmp_path, "--vis3d", str(tmp_path / "v.glb"), "--all")
    scene = trimesh.load(tmp_path / "v.glb")
    assert sum(n.startswith("gripper_") for n in scene.graph.nodes_geometry) == len(doc["grasps"]) > 4
    assert main(["detect", str(FIXTURE), "--json", str(tmp_path / "x.json"), "--vis3d", str(tmp_path / "v.png")]) == 2
    assert "--vis3d" in capsys.readouterr().err


def test_evaluate_vis_writes_the_3d_view_beside_the_picture(tmp_path):
    args = ["evaluate", str(FIXTURE), "--json", str(tmp_path / "e.json"), "--vis", str(tmp_path / "vis")]
    for s in FAST:
        args += ["--set", s]
    assert main(args) == 0
    doc = json.loads((tmp_path / "e.json").read_text())
    page = tmp_path / "vis" / f"{FIXTURE.name}.html"
    assert (tmp_path / "vis" / f"{FIXTURE.name}.png").exists() and page.exists()
    scene = trimesh.load(io.BytesIO(glb_from_html(page.read_text())), file_type="glb")
    n = sum(node.startswith("gripper_") for node in scene.graph.nodes_geometry)
    assert n == doc["per_scene"][0]["grasps"] == 4


def test_sim_trials_writes_a_3d_view_per_attempt(tmp_path):
    out = tmp_path / "t.json"
    args = ["sim-trials", "--scene-type", "packed", "--objects", "1", "--rounds", "1", "--json", str(out),
            "--vis3d-dir", str(tmp_path / "v")]
    for s in FAST:
        args += ["--set", s]
    assert main(args) == 0
    records = [json.loads(x) for x in (tmp_path / "t.attempts.jsonl").read_text().splitlines()]
    pages = sorted((tmp_path / "v").glob("round000_attempt*.html"))
    assert len(pages) == len(records) >= 1
    scene = trimesh.load(io.BytesIO(glb_from_html(pages[0].read_text())), file_type="glb")
    assert sum(n.startswith("gripper_") for n in scene.graph.nodes_geometry) >= 1
