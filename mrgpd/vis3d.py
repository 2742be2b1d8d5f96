"""A 3D view that needs no display: the scene as binary glTF (trimesh's exporter), alone (.glb, for
any glTF viewer) or inside one self-contained HTML file with mrgpd's own small WebGL viewer
(mrgpd/vis3d_viewer.js; nothing is fetched when the page is opened).

The scene, world frame (metres): the observed cloud (points no object holds in the camera's
colours, each object's points in its mask colour, as mrgpd.vis draws masks), one gripper mesh per
grasp (node `gripper_<i>`, the gripper file's finger and palm boxes at the grasp's width, coloured
by score from red, the lowest shown, to green, the highest), and for RGB-D input the table top
(z = perception.table_height, or 0) and the workspace crop box as lines.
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
from .vis import _colour

VIEWER_JS = Path(__file__).with_name("vis3d_viewer.js")
SUFFIXES = (".html", ".glb")


def gripper_mesh(gripper: GripperGeometry, width: float) -> trimesh.Trimesh:
    """The hand in its grasp frame at opening `width` (m): two finger boxes, the palm, and a wrist
    bar back to the flange."""
    centres, half = gripper.finger_boxes(width)
    boxes = [(centres[i], half[i]) for i in range(2)]
    boxes.append(gripper.palm_box())
    palm_back = -gripper.finger_depth / 2 - gripper.palm_depth
    flange_z = float(gripper.T_grasp_frame("flange")[2, 3])
    if flange_z < palm_back - 1e-6:
        r = min(gripper.palm_height, gripper.finger_thickness * 2) / 2
        boxes.append((np.array([0.0, 0.0, (palm_back + flange_z) / 2]), np.array([r, r, (palm_back - flange_z) / 2])))
    # One unit box scaled and moved per part (not a trimesh box each: --all draws hundreds of hands).
    unit_v, unit_f = _unit_box()
    vertices = np.concatenate([unit_v * np.asarray(h, np.float64) + np.asarray(c, np.float64) for c, h in boxes])
    faces = np.concatenate([unit_f + len(unit_v) * i for i in range(len(boxes))])
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


@functools.lru_cache(maxsize=1)
def _unit_box() -> tuple[np.ndarray, np.ndarray]:
    """(8,3) corners at +-1 and (12,3) outward-wound triangles of trimesh's box."""
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    return np.asarray(box.vertices), np.asarray(box.faces)


def score_colours(scores: np.ndarray) -> np.ndarray:
    """(N,4) uint8 RGBA: red for the lowest score shown, green for the highest (all green if equal)."""
    s = np.asarray(scores, dtype=np.float64)
    span = float(s.max() - s.min()) if len(s) else 0.0
    t = (s - s.min()) / span if span > 0 else np.ones(len(s))
    return np.stack([(1 - t) * 220 + 20, t * 180 + 40, np.full(len(s), 40.0), np.full(len(s), 255.0)],
                    axis=1).astype(np.uint8)


def build_scene(result, grasps: GraspSet, gripper: GripperGeometry, frame=None, cfg=None) -> trimesh.Scene:
    """The trimesh Scene of a PipelineResult (world frame) and `grasps` (world) to show.
    frame: the RGBDFrame (camera colours for unheld points; table and workspace drawn) or None."""
    if grasps.frame != "world":
        raise ValueError("build_scene: grasps must be in the world frame")
    scene = trimesh.Scene()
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
        scene.add_geometry(trimesh.PointCloud(rest, colors=colours), node_name="cloud", geom_name="cloud")
    for o in result.objects:
        if len(o.points):
            c = np.array(_colour(int(o.instance_id)) + (255,), np.uint8)
            name = f"object_{int(o.instance_id)}_{o.label}"
            scene.add_geometry(trimesh.PointCloud(o.points, colors=np.tile(c, (len(o), 1))), node_name=name,
                               geom_name=name)
    for i, c in enumerate(score_colours(grasps.scores)):
        mesh = gripper_mesh(gripper, float(grasps.widths[i]))
        mesh.visual.face_colors = c
        scene.add_geometry(mesh, node_name=f"gripper_{i}", geom_name=f"gripper_{i}", transform=grasps.poses[i])
    if frame is not None and cfg is not None:
        lo, hi = np.asarray(cfg.perception.workspace_min, float), np.asarray(cfg.perception.workspace_max, float)
        z = cfg.perception.table_height or 0.0
        table = trimesh.creation.box(extents=[hi[0] - lo[0], hi[1] - lo[1], 0.002])
        table.apply_translation([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, z - 0.001])
        table.visual.face_colors = [120, 110, 95, 90]
        scene.add_geometry(table, node_name="table", geom_name="table")
        corners = np.array([[x, y, zz] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for zz in (lo[2], hi[2])])
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        scene.add_geometry(trimesh.load_path(corners[np.array(edges)]), node_name="workspace",
                           geom_name="workspace")
    return scene


def glb_bytes(scene: trimesh.Scene) -> bytes:
    return scene.export(file_type="glb")


def html_page(glb: bytes, title: str, legend: list[tuple[str, np.ndarray]]) -> str:
    """One self-contained page: the GLB as base64 in <script id="mrgpd-glb">, the viewer inline."""
    rows = "".join(f'<div><span style="background:rgb({c[0]},{c[1]},{c[2]})"></span>{html.escape(t)}</div>'
                   for t, c in legend)
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>html,body{{margin:0;height:100%;overflow:hidden;font:13px sans-serif}}
#mrgpd-canvas{{width:100%;height:100%;display:block}}
#mrgpd-legend{{position:absolute;top:8px;left:8px;background:rgba(255,255,255,.85);padding:6px 8px;border-radius:4px}}
#mrgpd-legend span{{display:inline-block;width:10px;height:10px;margin-right:6px}}</style></head>
<body><canvas id="mrgpd-canvas"></canvas>
<div id="mrgpd-legend"><b>{html.escape(title)}</b>{rows}<div style="color:#666">drag: orbit, wheel: zoom,
shift-drag: pan</div></div>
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


__all__ = ["build_scene", "glb_bytes", "glb_from_html", "gripper_mesh", "html_page", "write_vis3d"]
