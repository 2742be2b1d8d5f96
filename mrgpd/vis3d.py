"""A 3D view that needs no display: the scene (mrgpd.formats.glb) alone as .glb, for any glTF
viewer, or inside one self-contained HTML file with mrgpd's own small WebGL viewer
(mrgpd/vis3d_viewer.js, which orbits glTF's +y; nothing is fetched when the page is opened), with a
legend of the score colours and the grasps.
"""
from __future__ import annotations

import base64
import html
from pathlib import Path

import numpy as np

from .colours import SCORE_STOPS
from .errors import InputError
from .formats.glb import build_scene, glb_bytes, score_colours
from .gripper import GripperGeometry
from .io import atomic_write_bytes
from .types import GraspSet

VIEWER_JS = Path(__file__).with_name("vis3d_viewer.js")
SUFFIXES = (".html", ".glb")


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


__all__ = ["VIEWER_JS", "glb_from_html", "html_page", "write_vis3d"]
