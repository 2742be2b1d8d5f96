"""Depth self-calibration against a known support plane.

Error model: one range scale per view, about the camera centre. A measured point lies on
its true point's viewing ray at g times its true range, p_measured = c + g (p_true - c),
with c the camera centre and g the same for every pixel. This is the benchmark's Gamma
noise (VGN/GIGA draw one factor per image, sd 3 %) and, to first order, a real depth
camera's calibration and temperature drift (a few millimetres per metre). It is not a
depth offset, a per-pixel error or a tilt of the extrinsics: those leave residuals, which
`residual_m` reports.

A table at a known world height h makes g observable: a horizontal plane stays horizontal
under the scaling, at z = c_z + g (h - c_z), so each table point gives g = (z - c_z) /
(h - c_z). The table is the support plane (mrgpd.support_plane, up = world +z) among the
points whose g would lie in SEARCH_RANGE, and g is the median over its inliers. Depth is
then divided by g before anything is planned. A g outside `valid_range` is reported with
a warning and not applied (a stated table height that is wrong would otherwise move the
whole scene): never a silent fix.

Where the height comes from (`table_height_for`): perception.table_height in the user's
config, else the height the input states (a recorded scene's camera.json, the simulator's
frames); perception.table_prior false withholds both, and a frame whose world frame was
made from its own support plane has nothing to calibrate against.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .config import PerceptionConfig
from .geometry import deproject, transform_points
from .support_plane import find_support_plane
from .types import RGBDFrame

SEARCH_RANGE = (0.75, 1.33)   # scales the table is looked for at (wider than any valid range: it is reported)
SEED = 0                      # the plane fit is seeded: a frame always gives the same estimate
POINT_STRIDE = 16             # every 16th valid pixel (about 14,000 at 640x480): the median needs no more
MIN_INLIERS = 200
MIN_CAMERA_HEIGHT = 0.05      # m, a camera this close to the table's height sees no scale in it
TABLE_DISTANCE = 0.005        # m, the plane fit's smallest band (it grows with the noise)
TABLE_MIN_FRACTION = 0.2      # of the points searched


@dataclass(frozen=True)
class DepthScale:
    """The view's range scale and what was done with it.

    estimate: g, measured range / true range (None where not estimated).  applied: depth was
    divided by `estimate`.  table_height: world z (m) of the table it was measured against (None:
    none known).  source: where that height came from ('config', 'scene', or 'none').
    inliers: table points the median was taken over.  residual_m: RMS height (m) of those points
    above the known table after the rescaling (what the one-scale model leaves).  warning: a
    one-line reason when a height was known but nothing was applied, else None.
    """

    estimate: float | None
    applied: bool
    table_height: float | None
    source: str
    inliers: int = 0
    residual_m: float | None = None
    warning: str | None = None

    def to_json(self) -> dict:
        """The result document's `depth_scale` field (docs/FORMATS.md)."""
        return {"estimate": self.estimate, "applied": self.applied, "table_height": self.table_height,
                "source": self.source, "inliers": self.inliers, "residual_m": self.residual_m,
                "warning": self.warning}


NOT_KNOWN = DepthScale(None, False, None, "none")


def table_height_for(frame: RGBDFrame, cfg: PerceptionConfig, table_prior: bool = True) -> tuple[float | None, str]:
    """(world z of the table to calibrate against, its source) for `frame`, or (None, 'none');
    `table_prior` False (or cfg.table_prior false) withholds it."""
    if not (cfg.table_prior and table_prior):
        return None, "none"
    if frame.world_from_support:
        return None, "none"  # the world was made from this plane: it lies at z = 0 whatever the scale
    if cfg.table_height is not None:
        return float(cfg.table_height), "config"
    if frame.table_height is not None:
        return float(frame.table_height), "scene"
    return None, "none"


def estimate_depth_scale(points_world: np.ndarray, camera_world: np.ndarray, table_height: float,
                         valid_range: tuple[float, float], source: str = "config") -> DepthScale:
    """The range scale g of a view from its table, known to lie at world z = `table_height` (m).

    points_world: (N,3) the view's points in the world frame (m); camera_world: (3,) the camera
    centre there. Returns a DepthScale with applied=True when g lies in `valid_range`."""
    c_z = float(np.asarray(camera_world)[2])
    known = {"table_height": float(table_height), "source": source}
    span = table_height - c_z
    if abs(span) < MIN_CAMERA_HEIGHT:
        return DepthScale(None, False, **known,
                          warning=f"depth scale: the camera is {abs(span) * 100:.1f} cm from the table's height; "
                                  "no scale can be measured")
    g_point = (points_world[:, 2] - c_z) / span
    near = points_world[(g_point > SEARCH_RANGE[0]) & (g_point < SEARCH_RANGE[1])]
    support = find_support_plane(near, np.random.default_rng(SEED), TABLE_DISTANCE, TABLE_MIN_FRACTION,
                                 np.asarray(camera_world, np.float64), np.array([0.0, 0.0, 1.0]))
    inliers = near[support.inliers] if support.found else near[:0]
    if len(inliers) < MIN_INLIERS:
        why = support.reason or f"{len(inliers)} table points"
        return DepthScale(None, False, **known,
                          warning=f"depth scale: no table found near z = {table_height:g} m ({why}); depth taken as measured")
    g = float(np.median((inliers[:, 2] - c_z) / span))
    residual = float(np.sqrt(np.mean((c_z + (inliers[:, 2] - c_z) / g - table_height) ** 2)))
    lo, hi = valid_range
    if not lo <= g <= hi:
        return DepthScale(g, False, **known, inliers=len(inliers), residual_m=residual,
                          warning=f"depth scale: the table at z = {table_height:g} m gives a range scale of {g:.3f}, "
                                  f"outside perception.depth_scale_range [{lo:g}, {hi:g}]: not applied "
                                  "(is the table height right?)")
    return DepthScale(g, True, **known, inliers=len(inliers), residual_m=residual)


def calibrate_frame(frame: RGBDFrame, cfg: PerceptionConfig, table_prior: bool = True
                    ) -> tuple[RGBDFrame, DepthScale]:
    """`frame` with its depth divided by its range scale (where a table height is known and
    the scale is valid), and the DepthScale found. The frame must have its T_world_camera."""
    height, source = table_height_for(frame, cfg, table_prior)
    if height is None:
        return frame, NOT_KNOWN
    points_camera, _ = deproject(frame.depth_m, frame.intrinsics)
    points_camera = points_camera[::POINT_STRIDE]
    T = np.asarray(frame.T_world_camera, dtype=np.float64)
    scale = estimate_depth_scale(transform_points(T, points_camera), T[:3, 3], height,
                                 tuple(cfg.depth_scale_range), source)
    if not scale.applied:
        return frame, scale
    return replace(frame, depth_m=(frame.depth_m / np.float32(scale.estimate)).astype(np.float32)), scale
