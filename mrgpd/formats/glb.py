"""The 3D view's scene as binary glTF 2.0 (trimesh's exporter), for any glTF viewer and for the
self-contained page of mrgpd.vis3d.

glTF is +y up and mrgpd's world frame +z up, so every node hangs under one root node, `world_z_up`,
whose matrix (a rotation of -90 degrees about x: world +z -> glTF +y, world +y -> glTF -z) stands
the scene upright in any glTF viewer; under it, node transforms and vertices are in mrgpd's world
frame (metres), unchanged. The scene: the observed cloud (points no object holds in the camera's
colours, each object's points in its instance colour, mrgpd.colours), one gripper per grasp (node
`gripper_<i>`: the edges of the gripper file's finger and palm boxes at the grasp's width, as thin
lines that leave the object visible, coloured by score on the fixed scale of mrgpd.colours: red 0,
yellow 0.5, green 1; its extras hold its score and the scale), and for RGB-D input the table top
(z = perception.table_height, or 0) and the workspace crop box as lines.
"""
from __future__ import annotations

import functools

import numpy as np
import trimesh

from ..colours import SCORE_SCALE_TEXT, SCORE_STOPS, instance_rgb, score_rgb
from ..gripper import GripperGeometry
from ..types import GraspSet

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
            c = np.array(instance_rgb(int(o.instance_id)) + (255,), np.uint8)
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


__all__ = ["ROOT_NODE", "T_GLTF_WORLD", "build_scene", "glb_bytes", "gripper_mesh", "gripper_wireframe",
           "score_colours"]
