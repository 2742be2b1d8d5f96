"""A 3D view that needs no display: the scene as binary glTF (trimesh's exporter), alone (.glb, for
any glTF viewer) or inside one self-contained HTML file with mrgpd's own small WebGL viewer
(mrgpd/vis3d_viewer.js; nothing is fetched when the page is opened).

glTF is +y up and mrgpd's world frame +z up, so every node hangs under one root node, `world_z_up`,
whose matrix (a rotation of -90 degrees about x: world +z -> glTF +y, world +y -> glTF -z) stands
the scene upright in any glTF viewer; under it, node transforms and vertices are in mrgpd's world
frame (metres), unchanged. The scene: the observed cloud (points no object holds in the camera's
colours, each object's points in its mask colour, as mrgpd.vis draws masks), one gripper per grasp
(node `gripper_<i>`: the edges of the gripper file's finger and palm boxes at the grasp's width, as
thin lines that leave the object visible, coloured by score on mrgpd.vis's fixed scale: red 0,
yellow 0.5, green 1; the mesh's extras hold its score and the scale), and for RGB-D input the
table top (z = perception.table_height, or 0) and the workspace crop box as lines.
"""
from __future__ import annotations

import base64
import functools
import html
from pathlib import Path

import numpy as np
import trimesh

from .errors import InputError
from .gripper import GripperGeometry
from .io import atomic_write_bytes
from .types import GraspSet
from .vis import SCORE_SCALE_TEXT, SCORE_STOPS, _colour, score_rgb

VIEWER_JS = Path(__file__).with_name("vis3d_viewer.js")
SUFFIXES = (".html", ".glb")
ROOT_NODE = "world_z_up"
# glTF's frame from mrgpd's world frame: -90 degrees about x (exact, not via cos/sin).
T_GLTF_WORLD = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])


def _gripper_boxes(gripper: GripperGeometry, width: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """(centre (3,), half extents (3,)) of the hand's boxes in its grasp frame (m) at opening
    `width`: two fingers, the palm, and a wrist bar back to the flange where it is behind the palm."""
    centres, half = gripper.finger_boxes(width)
    boxes = [(np.asarray(centres[i], np.float64), np.asarray(half[i], np.float64)) for i in range(2)]
    boxes.append(tuple(np.asarray(x, np.float64) for x in gripper.palm_box()))
    palm_back = -gripper.finger_depth / 2 - gripper.palm_depth
    flange_z = float(gripper.T_grasp_frame("flange")[2, 3])
    if flange_z < palm_back - 1e-6:
        r = min(gripper.palm_height, gripper.finger_thickness * 2) / 2
        boxes.append((np.array([0.0, 0.0, (palm_back + flange_z) / 2]), np.array([r, r, (palm_back - flange_z) / 2])))
    return boxes


def gripper_mesh(gripper: GripperGeometry, width: float) -> trimesh.Trimesh:
    """The hand in its grasp frame at opening `width` (m), solid: two finger boxes, the palm, and a
    wrist bar back to the flange."""
    boxes = _gripper_boxes(gripper, width)
    # One unit box scaled and moved per part (not a trimesh box each: --all draws hundreds of hands).
    unit_v, unit_f = _unit_box()
    vertices = np.concatenate([unit_v * h + c for c, h in boxes])
    faces = np.concatenate([unit_f + len(unit_v) * i for i in range(len(boxes))])
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


def gripper_wireframe(gripper: GripperGeometry, width: float) -> np.ndarray:
    """Line segments (S,2,3), grasp frame (m), of the hand at opening `width`: the 12 edges of each
    of `gripper_mesh`'s boxes (same bounds), drawn as lines so that the object stays visible."""
    boxes = _gripper_boxes(gripper, width)
    unit_v, _ = _unit_box()
    edges = _unit_box_edges()
    corners = np.stack([unit_v * h + c for c, h in boxes])          # (B,8,3)
    return corners[:, edges].reshape(-1, 2, 3)


@functools.lru_cache(maxsize=1)
def _unit_box_edges() -> np.ndarray:
    """(12,2) corner indices of the unit box's edges (corners one coordinate apart)."""
    v, _ = _unit_box()
    pairs = [(a, b) for a in range(8) for b in range(a + 1, 8) if np.count_nonzero(v[a] != v[b]) == 1]
    return np.array(pairs)


@functools.lru_cache(maxsize=1)
def _unit_box() -> tuple[np.ndarray, np.ndarray]:
    """(8,3) corners at +-1 and (12,3) outward-wound triangles of trimesh's box."""
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    return np.asarray(box.vertices), np.asarray(box.faces)


def score_colours(scores: np.ndarray) -> np.ndarray:
    """(N,4) uint8 RGBA of (N,) scores on the fixed scale (mrgpd.vis.score_rgb: red 0, yellow 0.5,
    green 1), whatever the other scores are."""
    rgb = score_rgb(scores)
    return np.c_[rgb, np.full(len(rgb), 255, np.uint8)]


def build_scene(result, grasps: GraspSet, gripper: GripperGeometry, frame=None, cfg=None) -> trimesh.Scene:
    """The trimesh Scene of a PipelineResult (world frame) and `grasps` (world) to show.
    frame: the RGBDFrame (camera colours for unheld points; table and workspace drawn) or None."""
    if grasps.frame != "world":
        raise ValueError("build_scene: grasps must be in the world frame")
    scene = trimesh.Scene()
    # Everything under the root node that turns z-up into glTF's y-up (see the module's docstring).
    scene.graph.update(frame_from=scene.graph.base_frame, frame_to=ROOT_NODE, matrix=T_GLTF_WORLD)
    scene.metadata.update(up="+y: node world_z_up turns mrgpd's z-up world frame (metres) into glTF's frame",
                          grasp_colour=SCORE_SCALE_TEXT, grasp_colour_stops=SCORE_STOPS.tolist())

    def add(geometry, name, transform=None):
        scene.add_geometry(geometry, node_name=name, geom_name=name, parent_node_name=ROOT_NODE,
                           transform=transform)

    pts, pix = np.asarray(result.scene.points), np.asarray(result.scene.pixel_index)
    held = np.zeros(len(pts), bool)
    for o in result.objects:
        held |= np.isin(pix, o.pixel_index[o.pixel_index >= 0]) & (pix >= 0)
    rest = pts[~held]
    if frame is not None and len(rest):
        flat = frame.color.reshape(-1, 3)
        idx = pix[~held]
        rgb = np.where((idx >= 0)[:, None], flat[np.clip(idx, 0, len(flat) - 1)], 160)
        colours = np.c_[(0.5 * rgb + 90).astype(np.uint8), np.full(len(rest), 255, np.uint8)]
    else:
        colours = np.tile(np.array([150, 150, 150, 255], np.uint8), (len(rest), 1))
    if len(rest):
        add(trimesh.PointCloud(rest, colors=colours), "cloud")
    for o in result.objects:
        if len(o.points):
            c = np.array(_colour(int(o.instance_id)) + (255,), np.uint8)
            name = f"object_{int(o.instance_id)}_{o.label}"
            add(trimesh.PointCloud(o.points, colors=np.tile(c, (len(o), 1))), name)
    for i, c in enumerate(score_colours(grasps.scores)):
        segments = gripper_wireframe(gripper, float(grasps.widths[i]))
        hand = trimesh.load_path(segments)
        hand.colors = np.tile(c, (len(hand.entities), 1))
        hand.metadata.update(score=float(grasps.scores[i]), colour=SCORE_SCALE_TEXT)
        add(hand, f"gripper_{i}", grasps.poses[i])
    if frame is not None and cfg is not None:
        lo, hi = np.asarray(cfg.perception.workspace_min, float), np.asarray(cfg.perception.workspace_max, float)
        z = cfg.perception.table_height or 0.0
        table = trimesh.creation.box(extents=[hi[0] - lo[0], hi[1] - lo[1], 0.002])
        table.apply_translation([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, z - 0.001])
        table.visual.face_colors = [120, 110, 95, 90]
        add(table, "table")
        corners = np.array([[x, y, zz] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for zz in (lo[2], hi[2])])
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        add(trimesh.load_path(corners[np.array(edges)]), "workspace")
    return scene


def glb_bytes(scene: trimesh.Scene) -> bytes:
    return scene.export(file_type="glb")


def html_page(glb: bytes, title: str, legend: list[tuple[str, np.ndarray]]) -> str:
    """One self-contained page: the GLB as base64 in <script id="mrgpd-glb">, the viewer inline, and
    the legend: the score colour scale (fixed: red 0, yellow 0.5, green 1) and one row per
    (text, RGB(A) colour) of `legend`. Nothing on it is fetched (no script, style, font or image)."""
    rows = "".join(f'<div><span style="background:rgb({c[0]},{c[1]},{c[2]})"></span>{html.escape(t)}</div>'
                   for t, c in legend)
    stops = ",".join(f"rgb({int(r)},{int(g)},{int(b)}) {100 * s:g}%" for s, r, g, b in SCORE_STOPS)
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>html,body{{margin:0;height:100%;overflow:hidden;font:13px sans-serif}}
#mrgpd-canvas{{width:100%;height:100%;display:block}}
#mrgpd-legend{{position:absolute;top:8px;left:8px;background:rgba(255,255,255,.85);padding:6px 8px;border-radius:4px;
max-height:calc(100% - 32px);overflow:auto}}
#mrgpd-legend span{{display:inline-block;width:10px;height:10px;margin-right:6px}}
#mrgpd-scale{{margin:4px 0}}#mrgpd-scale .bar{{width:180px;height:10px;background:linear-gradient(to right,{stops})}}
#mrgpd-scale .ticks{{width:180px;display:flex;justify-content:space-between;color:#444}}</style></head>
<body><canvas id="mrgpd-canvas"></canvas>
<div id="mrgpd-legend"><b>{html.escape(title)}</b>
<div id="mrgpd-scale">grasp colour = score (the same colour for the same score in every view)
<div class="bar"></div><div class="ticks"><i>0</i><i>0.5</i><i>1</i></div></div>{rows}
<div style="color:#666">hands drawn as outlines; drag: orbit, wheel: zoom, shift-drag: pan</div></div>
<script id="mrgpd-glb" type="application/octet-stream">{base64.b64encode(glb).decode()}</script>
<script>{VIEWER_JS.read_text()}</script>
</body></html>
"""


def glb_from_html(text: str) -> bytes:
    """The GLB inside a page `html_page` wrote (for tests and for taking it out again)."""
    start = text.index('<script id="mrgpd-glb" type="application/octet-stream">')
    start = text.index(">", start) + 1
    return base64.b64decode(text[start:text.index("</script>", start)])


def write_vis3d(path: str | Path, result, grasps: GraspSet, gripper: GripperGeometry, frame=None, cfg=None,
                title: str = "mrgpd") -> Path:
    """Write the view to `path`: .glb (binary glTF) or .html (self-contained page)."""
    p = Path(path)
    if p.suffix.lower() not in SUFFIXES:
        raise InputError(f"--vis3d {p}: expected a .html or .glb file name")
    glb = glb_bytes(build_scene(result, grasps, gripper, frame, cfg))
    p.parent.mkdir(parents=True, exist_ok=True)
    if p.suffix.lower() == ".glb":
        atomic_write_bytes(p, glb)
        return p
    labels = result.labels()
    legend = [(f"grasp {i}: {labels.get(int(grasps.instance_ids[i]), 'object')} (id {int(grasps.instance_ids[i])}), "
               f"score {grasps.scores[i]:.3f}, width {1000 * grasps.widths[i]:.1f} mm", c)
              for i, c in enumerate(score_colours(grasps.scores))]
    atomic_write_bytes(p, html_page(glb, title, legend).encode())
    return p


__all__ = ["ROOT_NODE", "T_GLTF_WORLD", "build_scene", "glb_bytes", "glb_from_html", "gripper_mesh",
           "gripper_wireframe", "html_page", "score_colours", "write_vis3d"]
