"""Domain-randomised rendering of recorded scenes (config `render`, `record --set render.randomize=true`).

After a scene is built and settled (`World.reset_scene`, unchanged), `SceneRandomizer.render`
re-dresses and photographs it:

- objects: with probability `texture_prob` a procedural texture (value noise, stripes,
  checkers, dots or a smooth "photograph-like" colour field, made here with numpy), else a
  flat random colour; random specular colour;
- table: a random colour, with probability `table_texture_prob` a texture;
- distractors: 0..`distractors_max` flat sheets on the table, and (`background_prob`) a
  floor and walls around it, all visual-only (no collision, instance 0 in the ground truth);
- light: direction (elevation in `light_elevation_deg`), colour, ambient / diffuse /
  specular coefficients, shadows on with `shadow_prob`;
- camera: intrinsics with fx in `fx_range` (the 380-620 px of PrimeSense, Kinect, Xtion and
  RealSense colour cameras at 640x480), the principal point off centre, and a placement from
  overhead to oblique (`polar_range_deg`) at `distance_range` from a jittered look-at point,
  with a small roll.

With `render.arrangement: mixed`, `SceneRandomizer.reset_mixed` builds the scene instead of
the pile / packed generators: each object, in turn, standing upright, lying on its side,
touching an object already placed, or dropped onto one (stacked), then all settled.

Depth noise is the world's (`camera.noise`, applied by `World.render`), so a sensor model
selected there applies to randomised scenes too.

Textured objects need texture coordinates, which the meshes lack: each visual mesh is
written once, with a per-face box projection as UVs, to a temporary folder the randomizer
owns (deleted by `close()`), as are the texture images. Textures do not survive
`resetSimulation`, so each scene loads its own; PyBullet frees them with the scene.

All draws come from `numpy.random.default_rng([scene_seed, RENDER_STREAM])`, a stream apart
from the scene's own, so the objects and their poses are those of the unrandomised scene of
the same seed, and a scene's images depend only on its seed.
"""
from __future__ import annotations

import dataclasses
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pybullet
import trimesh

from ..config import Config, RenderConfig
from ..errors import InputError
from ..geometry import make_transform, matrix_to_quat_xyzw, rotation_about_z
from ..types import RGBDFrame
from .camera import Camera, side_view_pose
from .world import _load_mesh

#: second element of the render generator's seed (the scene's own stream is [seed] alone)
RENDER_STREAM = 7
TEXTURE_KINDS = ("noise", "stripes", "checkers", "dots", "field")
ARRANGEMENTS = ("scene", "mixed")
PLACEMENTS = ("standing", "lying", "touching", "stacked")


def _check_range(name: str, r, lo: float = -np.inf, hi: float = np.inf) -> tuple[float, float]:
    if not isinstance(r, (list, tuple)) or len(r) != 2 or not all(isinstance(v, (int, float)) for v in r) \
            or not (lo <= r[0] <= r[1] <= hi):
        raise InputError(f"render.{name}: expected [low, high] with {lo} <= low <= high <= {hi}, got {r!r}")
    return float(r[0]), float(r[1])


def validate_render_config(r: RenderConfig) -> None:
    """One-line InputError naming the first bad `render` setting."""
    for name in ("texture_prob", "table_texture_prob", "background_prob", "shadow_prob"):
        v = getattr(r, name)
        if not 0.0 <= v <= 1.0:
            raise InputError(f"render.{name}: expected a probability in [0, 1], got {v}")
    if not 8 <= r.texture_size <= 1024:
        raise InputError(f"render.texture_size: expected 8..1024 px, got {r.texture_size}")
    if r.arrangement not in ARRANGEMENTS:
        raise InputError(f"render.arrangement: expected one of {', '.join(ARRANGEMENTS)}, got {r.arrangement!r}")
    if r.distractors_max < 0:
        raise InputError(f"render.distractors_max: must be >= 0, got {r.distractors_max}")
    _check_range("fx_range", r.fx_range, 50.0, 5000.0)
    _check_range("distance_range", r.distance_range, 0.1, 3.0)
    _check_range("polar_range_deg", r.polar_range_deg, 0.0, 85.0)
    _check_range("light_elevation_deg", r.light_elevation_deg, 0.0, 90.0)
    for name in ("ambient_range", "diffuse_range", "specular_range"):
        _check_range(name, getattr(r, name), 0.0, 2.0)


# ---- procedural textures ------------------------------------------------------------

def _random_colour(rng: np.random.Generator) -> np.ndarray:
    """An RGB colour (3,) float in [0,1]: uniform hue, varied saturation and value."""
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(0, 255), rng.uniform(40, 255)]]], np.float32)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255.0


def _value_noise(size: int, rng: np.random.Generator, octaves: int = 4, base: int | None = None) -> np.ndarray:
    """(size,size) float in [0,1]: octaves of bicubically upsampled random grids."""
    base = base or int(rng.integers(2, 8))
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = min(size, base * 2 ** o)
        grid = rng.random((cells, cells)).astype(np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= float(rng.uniform(0.35, 0.65))
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6)


def _palette(t: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """Map t (H,W) in [0,1] through the piecewise-linear palette `colours` (n,3) -> (H,W,3)."""
    n = len(colours)
    x = np.clip(t, 0, 1) * (n - 1)
    i = np.minimum(x.astype(np.int64), n - 2)
    f = (x - i)[..., None]
    return colours[i] * (1 - f) + colours[i + 1] * f


def make_texture(kind: str, size: int, rng: np.random.Generator) -> np.ndarray:
    """A procedural texture (size,size,3) uint8 RGB of `kind` (one of TEXTURE_KINDS)."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    colours = np.stack([_random_colour(rng) for _ in range(int(rng.integers(2, 5)))])
    if kind == "noise":
        img = _palette(_value_noise(size, rng), colours)
    elif kind == "stripes":
        theta, freq = rng.uniform(0, np.pi), rng.uniform(2, 16)
        u = xx * np.cos(theta) + yy * np.sin(theta)
        wave = 0.5 + 0.5 * np.sin(2 * np.pi * freq * u + rng.uniform(0, 2 * np.pi))
        sharp = rng.uniform(1, 20)  # soft bands to hard-edged stripes
        img = _palette(1 / (1 + np.exp(-sharp * (wave - 0.5))), colours[:2])
    elif kind == "checkers":
        theta, cells = rng.uniform(0, np.pi / 2), rng.uniform(2, 12)
        u = xx * np.cos(theta) + yy * np.sin(theta)
        v = -xx * np.sin(theta) + yy * np.cos(theta)
        idx = (np.floor(u * cells) + np.floor(v * cells)).astype(np.int64) % 2
        img = colours[:2][idx]
    elif kind == "dots":
        img = np.zeros((size, size, 3)) + colours[0]
        canvas = np.ascontiguousarray((img * 255).astype(np.uint8))
        for _ in range(int(rng.integers(5, 40))):
            c = colours[1 + int(rng.integers(len(colours) - 1))]
            centre = tuple(int(v) for v in rng.integers(0, size, 2))
            cv2.circle(canvas, centre, int(rng.integers(2, max(3, size // 6))),
                       tuple(float(v) * 255 for v in c), -1, lineType=cv2.LINE_AA)
        img = canvas.astype(np.float64) / 255.0
    elif kind == "field":
        # Photograph-like: smooth colour blotches per channel around a base colour, plus grain.
        base = colours[0]
        img = np.stack([base[k] + rng.uniform(0.1, 0.5) * (_value_noise(size, rng, 3) - 0.5) for k in range(3)],
                       axis=-1)
        img += rng.normal(0, rng.uniform(0.0, 0.06), img.shape)
    else:
        raise InputError(f"texture kind {kind!r}: expected one of {', '.join(TEXTURE_KINDS)}")
    if kind != "field":  # a little shading variation and grain on every texture
        img = img * (0.85 + 0.3 * _value_noise(size, rng, 2))[..., None] + rng.normal(0, 0.02, img.shape)
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def write_uv_obj(mesh: trimesh.Trimesh, path: Path) -> Path:
    """Write `mesh` as an OBJ with texture coordinates: each face is projected onto the plane
    of its normal's dominant axis, coordinates scaled by the mesh's largest extent into [0,1]."""
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.faces, np.int64)
    lo, ext = v.min(axis=0), max(float(np.ptp(v, axis=0).max()), 1e-9)
    axis = np.abs(mesh.face_normals).argmax(axis=1)                     # (F,)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]                     # (F,2) the two axes kept
    corners = (v[f] - lo) / ext                                         # (F,3,3)
    uv = np.take_along_axis(corners, keep[:, None, :].repeat(3, axis=1), axis=2).reshape(-1, 2)
    lines = ["# mrgpd.sim.randomize: box-projected UVs"]
    lines += [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in v]
    lines += [f"vt {a:.5f} {b:.5f}" for a, b in uv]
    t = np.arange(1, 3 * len(f) + 1).reshape(-1, 3)
    lines += [f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(f + 1, t)]
    path.write_text("\n".join(lines) + "\n")
    return path


# ---- the randomizer ---------------------------------------------------------------------

class SceneRandomizer:
    """Dresses a settled World and renders it with random looks and camera; see the module docstring.

        rnd = SceneRandomizer(cfg)
        frame, info = rnd.render(world, seed)   # RGBDFrame with ground truth, and what was drawn
        rnd.close()
    """

    def __init__(self, cfg: Config) -> None:
        validate_render_config(cfg.render)
        self.cfg = cfg
        self.r = cfg.render
        self._tmp = Path(tempfile.mkdtemp(prefix="mrgpd_render_"))
        self._uv_meshes: dict[tuple[str, float], Path] = {}
        self._n_textures = 0

    def close(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None  # type: ignore[assignment]

    def __enter__(self) -> "SceneRandomizer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- pieces --
    def _texture(self, client, rng: np.random.Generator, size_factor: int = 1) -> int:
        """Load a new random texture into `client`; returns its id. The image files are slots
        reused scene after scene (PyBullet has read them by then)."""
        kind = TEXTURE_KINDS[int(rng.integers(len(TEXTURE_KINDS)))]
        img = make_texture(kind, self.r.texture_size * size_factor, rng)
        path = self._tmp / f"texture_{self._n_textures % 64:02d}.png"
        self._n_textures += 1
        if not cv2.imwrite(str(path), img[:, :, ::-1]):
            raise OSError(f"{path}: could not write a texture")
        return client.loadTexture(str(path))

    def _uv_mesh(self, visual: Path) -> Path:
        key = str(visual)
        if key not in self._uv_meshes:
            mesh = trimesh.load(str(visual), force="mesh", process=False)
            self._uv_meshes[key] = write_uv_obj(mesh, self._tmp / f"mesh_{len(self._uv_meshes):04d}.obj")
        return self._uv_meshes[key]

    def _dress_objects(self, world, rng: np.random.Generator) -> list[dict]:
        """Re-create each object's body with a textured (or flat) visual at its settled pose; the
        world's instance-id -> body map follows, so the ground truth is unchanged."""
        c = world.client
        looks = []
        for iid in sorted(world._bodies):
            body = world._bodies[iid]
            pos, orn = c.getBasePositionAndOrientation(body.uid)
            textured = bool(rng.random() < self.r.texture_prob)
            specular = float(rng.uniform(0.0, 1.0))
            if textured:
                vis = c.createVisualShape(pybullet.GEOM_MESH, fileName=str(self._uv_mesh(body.spec.visual)),
                                          meshScale=[body.spec.scale] * 3, rgbaColor=[1, 1, 1, 1],
                                          specularColor=[specular] * 3)
            else:
                colour = _random_colour(rng)
                vis = c.createVisualShape(pybullet.GEOM_MESH, fileName=str(body.spec.visual),
                                          meshScale=[body.spec.scale] * 3, rgbaColor=[*colour, 1.0],
                                          specularColor=[specular] * 3)
            uid = c.createMultiBody(0, world._collision_shape(body.spec), vis, basePosition=pos, baseOrientation=orn)
            if textured:
                c.changeVisualShape(uid, -1, textureUniqueId=self._texture(c, rng))
            c.removeBody(body.uid)
            body.uid = uid
            looks.append({"instance_id": int(iid), "textured": textured})
        return looks

    def _flat_box(self, client, half_extents, T: np.ndarray, rng: np.random.Generator, texture_prob: float) -> int:
        """A visual-only box (no collision: it cannot move the settled scene)."""
        vis = client.createVisualShape(pybullet.GEOM_BOX, halfExtents=list(map(float, half_extents)),
                                       rgbaColor=[*_random_colour(rng), 1.0])
        uid = client.createMultiBody(0, -1, vis, basePosition=T[:3, 3].tolist(),
                                     baseOrientation=matrix_to_quat_xyzw(T[:3, :3]).tolist())
        if rng.random() < texture_prob:
            client.changeVisualShape(uid, -1, textureUniqueId=self._texture(client, rng), rgbaColor=[1, 1, 1, 1])
        return uid

    def _dress_surroundings(self, world, rng: np.random.Generator) -> dict:
        c, r = world.client, self.r
        if rng.random() < r.table_texture_prob:
            # twice the size: the renderer samples textures nearest-texel, and the table is large
            c.changeVisualShape(world.table, -1, textureUniqueId=self._texture(c, rng, 2), rgbaColor=[1, 1, 1, 1])
        else:
            c.changeVisualShape(world.table, -1, rgbaColor=[*_random_colour(rng), 1.0])
        n_sheets = int(rng.integers(0, r.distractors_max + 1))
        for _ in range(n_sheets):  # paper, mats, trays' bottoms: thin sheets on the table top
            half = rng.uniform(0.03, 0.18, 2)
            xy = rng.uniform(-0.35, 0.35, 2)
            thick = float(rng.uniform(0.0003, 0.002))
            self._flat_box(c, [half[0], half[1], thick / 2],
                           make_transform(rotation_about_z(rng.uniform(0, np.pi)), np.r_[xy, thick / 2]), rng, 0.6)
        background = bool(rng.random() < r.background_prob)
        if background:  # a floor 0.6-0.9 m below the table top and walls 0.8-1.6 m from its centre
            floor_z = -float(rng.uniform(0.6, 0.9))
            self._flat_box(c, [3.0, 3.0, 0.01], make_transform(np.eye(3), [0, 0, floor_z - 0.01]), rng, 0.5)
            for k in range(4):
                d = float(rng.uniform(0.8, 1.6))
                R = rotation_about_z(k * np.pi / 2)
                T = make_transform(R, R @ np.array([d, 0.0, floor_z + 1.5]))
                self._flat_box(c, [0.01, 3.0, 1.5], T, rng, 0.5)
        return {"sheets": n_sheets, "background": background}

    def _camera(self, rng: np.random.Generator) -> tuple[Camera, np.ndarray, dict]:
        cam, r = self.cfg.camera, self.r
        fx = float(rng.uniform(*r.fx_range)) * cam.width / 640.0
        fy = fx * float(rng.uniform(0.99, 1.01))
        cx = cam.width / 2 + float(rng.uniform(-1, 1)) * r.principal_jitter
        cy = cam.height / 2 + float(rng.uniform(-1, 1)) * r.principal_jitter
        polar = float(rng.uniform(*r.polar_range_deg))
        azimuth = float(rng.uniform(0.0, 360.0))
        distance = float(rng.uniform(*r.distance_range))
        target = np.r_[rng.uniform(-1, 1, 2) * r.target_jitter, 0.0]
        roll = float(rng.uniform(-1, 1)) * r.roll_deg
        T_world_camera = side_view_pose(polar, azimuth, distance, target) @ make_transform(
            rotation_about_z(np.deg2rad(roll)), np.zeros(3))
        el, az = np.deg2rad(rng.uniform(*r.light_elevation_deg)), rng.uniform(0, 2 * np.pi)
        light = {
            "lightDirection": [float(np.cos(el) * np.cos(az)), float(np.cos(el) * np.sin(az)), float(np.sin(el))],
            "lightColor": [float(v) for v in rng.uniform(0.8, 1.0, 3)],
            "lightDistance": float(rng.uniform(1.0, 3.0)),
            "lightAmbientCoeff": float(rng.uniform(*r.ambient_range)),
            "lightDiffuseCoeff": float(rng.uniform(*r.diffuse_range)),
            "lightSpecularCoeff": float(rng.uniform(*r.specular_range)),
            "shadow": int(rng.random() < r.shadow_prob),
        }
        # The far plane at 4 m (a Kinect's range) at least, so the walls are seen, not the void.
        camera = Camera(dataclasses.replace(cam, fx=fx, fy=fy, cx=cx, cy=cy, far=max(cam.far, 4.0)), light=light)
        info = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "polar_deg": polar, "azimuth_deg": azimuth,
                "distance": distance, "roll_deg": roll, "target": target.tolist(), "light": light}
        return camera, T_world_camera, info

    # -- scenes --
    def reset_mixed(self, world, num_objects: int, split: str) -> list:
        """A new scene in `world` of `num_objects` objects of `split`, each standing, lying,
        touching a placed one or stacked on one (drawn from the world's generator, so from the
        scene's seed), settled, those outside the workspace removed; returns world.objects()."""
        s = world.cfg.sim
        rng = world.rng
        world._reset_physics()
        specs = world.object_set.sample(split, int(num_objects), rng)
        lim = s.workspace_size / 2 - s.packed_margin
        placed: list[int] = []
        for spec in specs:
            how = PLACEMENTS[int(rng.integers(len(PLACEMENTS)))] if placed else PLACEMENTS[int(rng.integers(2))]
            yaw = rotation_about_z(rng.uniform(0, 2 * np.pi))
            if how == "lying" or how == "stacked":
                tilt = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # 90 degrees about x: on its side
                R = yaw @ (tilt if how == "lying" or rng.random() < 0.5 else np.eye(3))
            else:
                R = yaw
            verts = _load_mesh(str(spec.collision), spec.scale).vertices @ R.T
            radius = float(np.linalg.norm(verts[:, :2], axis=1).max())
            if how in ("touching", "stacked"):
                base = world._bodies[placed[int(rng.integers(len(placed)))]]
                pos, _ = world.client.getBasePositionAndOrientation(base.uid)
                aabb_min, aabb_max = world.client.getAABB(base.uid)
                if how == "touching":  # beside it, the gap closed (the hulls' radii along a random direction)
                    d = rng.uniform(0, 2 * np.pi)
                    reach = 0.5 * max(aabb_max[0] - aabb_min[0], aabb_max[1] - aabb_min[1]) + radius
                    xy = np.asarray(pos[:2]) + reach * 0.8 * np.array([np.cos(d), np.sin(d)])
                    z = -float(verts[:, 2].min()) + 0.001
                else:  # dropped from just above its top, a little off centre
                    xy = np.asarray(pos[:2]) + rng.uniform(-0.01, 0.01, 2)
                    z = aabb_max[2] - float(verts[:, 2].min()) + 0.01
            else:
                xy = rng.uniform(-lim, lim, 2)
                z = -float(verts[:, 2].min()) + 0.001
            placed.append(world.add_object(spec, make_transform(R, np.r_[np.clip(xy, -lim, lim), z])))
            world.settle(max_steps=int(0.5 / s.time_step))
        world.settle()
        world.remove_outside_workspace()
        world._number()
        return world.objects()

    # -- the whole --
    def render(self, world, seed: int, noise: bool = True) -> tuple[RGBDFrame, dict]:
        """Dress `world`'s settled scene and render it; returns (frame with ground truth, what was
        drawn, for sim.json). The re-dressed objects are static bodies: until its next reset the
        world is for rendering only (as `record` uses it)."""
        rng = np.random.default_rng([int(seed), RENDER_STREAM])
        info = {"objects": self._dress_objects(world, rng), **self._dress_surroundings(world, rng)}
        camera, T_world_camera, cam_info = self._camera(rng)
        info.update(cam_info)
        saved = world.camera
        world.camera = camera
        try:
            frame = world.render(T_world_camera, noise=noise)
        finally:
            world.camera = saved
        return frame, info


__all__ = ["SceneRandomizer", "ARRANGEMENTS", "PLACEMENTS", "make_texture", "write_uv_obj", "validate_render_config", "TEXTURE_KINDS"]
