"""--vis3d: a self-contained HTML page (or a .glb) holding the scene as glTF, one gripper per grasp."""
from __future__ import annotations

import io
import json
import re
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh

from mrgpd.cli import main
from mrgpd.gripper import GripperGeometry
from mrgpd.types import poses_from_json
from mrgpd.formats.glb import ROOT_NODE, T_GLTF_WORLD, gripper_mesh, gripper_wireframe, score_colours
from mrgpd.vis3d import VIEWER_JS, glb_from_html, html_page

FIXTURE = Path(__file__).parent / "fixtures" / "scene_packed"
FAST = ["segmentation.kind=oracle", "scoring.kind=antipodal", "candidates.num_samples=200"]


def _detect(tmp_path, *extra):
    args = ["detect", str(FIXTURE), "--json", str(tmp_path / "d.json"), *extra]
    for s in FAST:
        args += ["--set", s]
    assert main(args) == 0
    return json.loads((tmp_path / "d.json").read_text())


def _gltf(glb: bytes) -> tuple[dict, bytes]:
    """The JSON and BIN chunks of a GLB."""
    chunks, off = {}, 12
    while off + 8 <= len(glb):
        n, kind = struct.unpack_from("<II", glb, off)
        chunks[kind] = glb[off + 8:off + 8 + n]
        off += 8 + n
    return json.loads(chunks[0x4E4F534A]), chunks[0x004E4942]


def _accessor(tree: dict, body: bytes, i: int) -> np.ndarray:
    """(count, n) array of glTF accessor `i` (tightly packed buffer views, as trimesh writes them)."""
    a = tree["accessors"][i]
    v = tree["bufferViews"][a["bufferView"]]
    dtype = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}[a["componentType"]]
    n = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[a["type"]]
    start = v.get("byteOffset", 0) + a.get("byteOffset", 0)
    return np.frombuffer(body, dtype, a["count"] * n, start).reshape(-1, n)


def _mesh_of_node(tree: dict, name: str) -> dict:
    return tree["meshes"][next(n["mesh"] for n in tree["nodes"] if n.get("name") == name)]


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
        np.testing.assert_allclose(T, T_GLTF_WORLD @ poses[i], atol=1e-6)  # at its grasp pose, under the root
        T_world, _ = scene.graph.get(frame_to=f"gripper_{i}", frame_from=ROOT_NODE)
        np.testing.assert_allclose(T_world, poses[i], atol=1e-6)  # world coordinates kept inside the root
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
    # Each hand is thin lines (glTF mode 1), no solid box, coloured by its own score on the fixed scale.
    tree, body = _gltf(glb_from_html(text))
    for i, grasp in enumerate(doc["grasps"]):
        (prim,) = _mesh_of_node(tree, f"gripper_{i}")["primitives"]
        assert prim["mode"] == 1
        colours = _accessor(tree, body, prim["attributes"]["COLOR_0"])
        assert (colours == score_colours([grasp["score"]])[0]).all()
        assert _mesh_of_node(tree, f"gripper_{i}")["extras"]["score"] == pytest.approx(grasp["score"])
    # The legend: the scale, and one row per grasp; nothing fetched.
    assert 'id="mrgpd-scale"' in text and "linear-gradient" in text
    assert text.count("score 0.") + text.count("score 1.") == len(doc["grasps"])
    assert "http://" not in text and "https://" not in text


def test_score_colours_are_absolute():
    green = score_colours([0.967])[0]
    assert (score_colours([0.967, 0.1])[0] == green).all() and (score_colours([0.99, 0.967])[1] == green).all()
    assert green[1] > 1.5 * green[0] and green[1] > 1.5 * green[2]   # green, even as the lowest one shown
    red, yellow, full = score_colours([0.0, 0.5, 1.0])
    assert red[0] > 2 * red[1] and yellow[0] > 150 and yellow[1] > 150 and yellow[2] < 100
    assert full[1] > 2 * full[0]
    # Out of range and NaN clip to the ends; the same score is always the same colour.
    np.testing.assert_array_equal(score_colours([-1.0, np.nan, 2.0]), score_colours([0.0, 0.0, 1.0]))
    assert (score_colours(np.full(5, 0.3)) == score_colours([0.3])[0]).all()


def test_glb_is_y_up_with_the_world_inside_its_root_node(tmp_path):
    doc = _detect(tmp_path, "--vis3d", str(tmp_path / "v.glb"))
    glb = (tmp_path / "v.glb").read_bytes()
    tree, body = _gltf(glb)
    (root,) = tree["scenes"][0]["nodes"]
    assert tree["nodes"][root]["name"] == ROOT_NODE
    M = np.array(tree["nodes"][root]["matrix"]).reshape(4, 4).T   # glTF matrices are column-major
    np.testing.assert_allclose(M @ [0, 0, 1, 0], [0, 1, 0, 0], atol=1e-12)   # world +z -> glTF +y (up)
    np.testing.assert_allclose(M @ [0, 1, 0, 0], [0, 0, -1, 0], atol=1e-12)  # world +y -> glTF -z
    np.testing.assert_allclose(M @ [1, 0, 0, 0], [1, 0, 0, 0], atol=1e-12)
    # Every drawn node hangs under the root.
    below, todo = set(), [root]
    while todo:
        n = todo.pop()
        below.add(n)
        todo += tree["nodes"][n].get("children", [])
    assert {i for i, n in enumerate(tree["nodes"]) if "mesh" in n} <= below
    # Loaded by a generic reader, the table lies flat (constant glTF y) and the objects stand above it.
    scene = trimesh.load(io.BytesIO(glb), file_type="glb")
    table = scene.geometry[scene.graph["table"][1]].copy().apply_transform(scene.graph["table"][0])
    assert np.ptp(table.vertices[:, 1]) < 0.003 and np.ptp(table.vertices[:, 0]) > 0.1
    for name in (n for n in scene.graph.nodes_geometry if n.startswith("object_")):
        T, geom = scene.graph[name]
        y = trimesh.transform_points(scene.geometry[geom].vertices, T)[:, 1]
        assert np.median(y) > table.vertices[:, 1].max()
    assert scene.metadata["grasp_colour"].startswith("grasp colour = score")
    assert len(doc["grasps"]) == sum(n.startswith("gripper_") for n in scene.graph.nodes_geometry)


def test_wireframe_is_the_box_edges():
    g = GripperGeometry.load("panda")
    seg = gripper_wireframe(g, 0.05)
    solid = gripper_mesh(g, 0.05)
    assert seg.shape == (12 * len(solid.vertices) // 8, 2, 3)
    np.testing.assert_allclose([seg.reshape(-1, 3).min(0), seg.reshape(-1, 3).max(0)], solid.bounds)
    # Each edge runs along one axis, and every edge end is a corner of a box.
    assert (np.count_nonzero(np.abs(seg[:, 0] - seg[:, 1]) > 1e-12, axis=1) == 1).all()
    corners = {tuple(np.round(v, 9)) for v in solid.vertices}
    assert {tuple(np.round(v, 9)) for v in seg.reshape(-1, 3)} == corners


def test_html_page_escapes_text_and_fetches_nothing():
    page = html_page(b"glTF", "<script>alert(1)</script>", [("<img src=x onerror=alert(2)>", np.array([1, 2, 3]))])
    assert "<script>alert(1)" not in page and "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "<img src=x" not in page
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", page)
    assert "@import" not in page and "url(" not in page   # no fetched style or font either


def test_viewer_shows_world_up_as_screen_up(tmp_path):
    node = shutil.which("node")
    if node is None:
        pytest.skip("node.js not installed")
    _detect(tmp_path, "--vis3d", str(tmp_path / "v.glb"))
    glb = (tmp_path / "v.glb").read_bytes()
    tree, _ = _gltf(glb)
    # The viewer on a fake DOM and WebGL context: it prints the view-projection matrix it drew with.
    script = (r"""
const fs = require("fs");
let mvp = null;
const gl = new Proxy({}, { get: (t, k) => {
  if (k === "uniformMatrix4fv") return (loc, tr, m) => { mvp = Array.from(m); };
  if (/^[A-Z_]+$/.test(k)) return 0;
  if (k === "getShaderParameter" || k === "getProgramParameter") return () => true;
  return () => ({});
}});
const el = { textContent: fs.readFileSync(process.argv[2], "utf8"), clientWidth: 800, clientHeight: 600,
             width: 0, height: 0, getContext: () => gl, addEventListener: () => {} };
global.document = { getElementById: () => el };
global.window = { devicePixelRatio: 1, addEventListener: () => {} };
global.atob = (s) => Buffer.from(s, "base64").toString("latin1");
eval(fs.readFileSync(process.argv[3], "utf8"));
console.log(JSON.stringify(mvp));
""")
    (tmp_path / "h.js").write_text(script)
    (tmp_path / "glb.b64").write_text(__import__("base64").b64encode(glb).decode())
    res = subprocess.run([node, str(tmp_path / "h.js"), str(tmp_path / "glb.b64"), str(VIEWER_JS)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    mvp = np.array(json.loads(res.stdout.strip().splitlines()[-1])).reshape(4, 4).T  # column-major
    # A point and the point 5 cm above it in mrgpd's world (z up), through the root node and the view.
    M = np.array(tree["nodes"][tree["scenes"][0]["nodes"][0]]["matrix"]).reshape(4, 4).T
    cloud = tree["accessors"][_mesh_of_node(tree, "cloud")["primitives"][0]["attributes"]["POSITION"]]
    lo, hi = np.array(cloud["min"]), np.array(cloud["max"])   # world frame: the cloud's node is the root's
    # The camera orbits the bounds' centre with no roll: world up through it is straight up on
    # screen, and the camera looks down on the table (a point above is nearer).
    p = np.r_[(lo + hi) / 2, 1.0]
    a, b = mvp @ M @ p, mvp @ M @ (p + [0, 0, 0.05, 0])
    assert a[3] > 0 and b[3] > 0                              # in front of the camera
    (ax, ay), (bx, by) = a[:2] / a[3], b[:2] / b[3]
    assert by > ay + 1e-3 and abs(bx - ax) < 1e-6 * (by - ay) + 1e-9   # up, and vertical
    assert b[3] < a[3]                                          # seen from above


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
