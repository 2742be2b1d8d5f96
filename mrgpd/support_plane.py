"""The support plane: the one table (or bin floor) finder every stage uses.

`find_support_plane` fits the plane objects stand on, or refuses, saying why. It is
noise-adaptive: the inlier band of the plane is estimated from the data, as the spread of
its inliers' residuals grown with range (structured-light and stereo depth noise grows
about as the square of the range), so a real table seen with 2-3 mm of noise is found
where a fixed 5 mm band with a 1.5 mm median test refused it. A plane is a support only
when its normal faces the camera (within MAX_VIEW_ANGLE_DEG), it is within MAX_TILT_DEG of
the set-up's up axis when that is known, it holds `min_fraction` of the points, its
residuals are peaked (a band cut out of a curved object is not), and almost nothing lies
just under it (objects stand on it; a plane across the top of a pile has the pile and
the bin floor beneath). Hypotheses are tried in turn (sequential RANSAC, the inliers of a
refused plane removed): so in a bin the pile's top is refused and the floor is found, and
the bin's walls stay obstacles.

Where no plane can be trusted the result says so (`found` False, `reason`) and carries a
`floor`: a plane with the up axis (or the direction towards the camera) through the
lowest observed points, which every hand must stay above instead of planning as if there
were no table.

Planes are (4,) arrays [a, b, c, d] with unit normal (a, b, c): the signed distance of a
point p is n . p + d, positive on the side the objects stand on (the camera's side).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from .errors import InputError
from .geometry import deproject, fit_plane_ransac, invert, voxel_downsample

RANSAC_ITERATIONS = 200        # random triplets; the table holds most points, so few suffice
RANSAC_EVAL_POINTS = 5000      # hypotheses are scored on this many random points (the refit uses all)
MAX_HYPOTHESES = 3             # planes tried in turn, each after removing the previous one's inliers
BAND_SIGMAS = 3.0              # inlier band = this many estimated noise sigmas (at each point's range)
MAX_BAND = 0.02                # m, the band never grows past this
MAX_NOISE = 0.008              # m, an inlier spread (sigma at the inliers' median range) above this is no sensor's
MIN_PEAKED = 0.7               # share of the band's points within half the band (Gaussian: 0.87; uniform: 0.5)
MAX_BELOW_SHARE = 0.1          # off-plane points just below the plane, as a share of all off-plane points
BELOW_SLAB = 0.15              # m, "just below": points further down (the floor beyond a table's edge) do not count
FOOTPRINT = 0.01               # m, a ray crossing the plane this close to an inlier crosses the support
PARALLEL_DEG = 10.0            # a lower support (a bin's floor under a pile's top) is parallel within this
MAX_TILT_DEG = 25.0            # with a known up axis, the support is within this of horizontal
MAX_VIEW_ANGLE_DEG = 85.0      # the normal must face the camera within this (grazing planes are walls)
HEIGHT_BAND = 0.06             # m, with a known table height only points this close to it are fitted
FLOOR_PERCENTILE = 0.5         # the refusal's floor passes through this percentile of the points' heights
MIN_POINTS = 50
NOISE_ITERATIONS = 3


@dataclass
class SupportPlane:
    """A support-plane finding, in the frame of the points it was fitted to.

    plane: (4,) the support plane (normal towards the camera / up), None when refused.
    floor: (4,) the plane every hand must stay above: `plane` when found, else the refusal's
      plane through the lowest observed points (None when there were no points or no up/camera).
    found: whether a support plane was trusted.  reason: why not ("" when found).
    band: m, inlier half-width used downstream (points within it are the plane, not obstacles).
    noise: m, estimated 1-sigma residual of the plane's inliers at their median range.
    inlier_fraction: share of the points within the band.  inliers: (N,) bool, of the points fitted.
    """

    plane: np.ndarray | None
    floor: np.ndarray | None
    found: bool
    reason: str
    band: float
    noise: float = 0.0
    inlier_fraction: float = 0.0
    inliers: np.ndarray | None = field(default=None, repr=False)

    def transformed(self, T: np.ndarray) -> "SupportPlane":
        """The same finding with its planes in another frame (T maps this frame's points there)."""
        return SupportPlane(transform_plane(self.plane, T), transform_plane(self.floor, T), self.found, self.reason,
                            self.band, self.noise, self.inlier_fraction, self.inliers)

    def to_json(self) -> dict:
        """The result document's `support_plane` field."""
        return {"found": bool(self.found), "reason": self.reason or None,
                "plane": None if self.plane is None else [float(v) for v in self.plane],
                "floor": None if self.floor is None else [float(v) for v in self.floor],
                "band_m": float(self.band), "noise_m": float(self.noise),
                "inlier_fraction": float(self.inlier_fraction)}

    def warning(self) -> str | None:
        """The one-line warning a refusal prints (None when a plane was found)."""
        if self.found:
            return None
        return (f"warning: no support plane could be trusted ({self.reason}); hands are kept above the "
                "lowest observed points instead")


def transform_plane(plane: np.ndarray | None, T: np.ndarray) -> np.ndarray | None:
    """A plane (4,) under the rigid transform T (4,4) mapping its frame's points to another frame."""
    if plane is None:
        return None
    T = np.asarray(T, dtype=np.float64)
    n = T[:3, :3] @ plane[:3]
    return np.concatenate([n, [plane[3] - n @ T[:3, 3]]])


def _floor(points: np.ndarray, up: np.ndarray | None) -> np.ndarray | None:
    if up is None or len(points) == 0:
        return None
    h = points @ up
    return np.concatenate([up, [-float(np.percentile(h, FLOOR_PERCENTILE))]])


def _refuse(points, up, band, reason, noise=0.0, fraction=0.0) -> SupportPlane:
    return SupportPlane(None, _floor(points, up), False, reason, band, noise, fraction,
                        np.zeros(len(points), bool))


def _adapt_band(points, plane, ranges, distance):
    """Iterate (noise estimate -> per-point band -> least-squares refit) from a RANSAC plane.

    The noise model is sigma(range) = s * range^2, s from the median |residual| / range^2 of
    the inliers below the plane (1.4826 * MAD). While the band stays at `distance` everywhere, the RANSAC
    plane is kept as it is. Returns (plane, band per point (N,), s)."""
    normal, d0 = plane[:3].copy(), float(plane[3])
    band = np.full(len(points), distance)
    s = 0.0
    r2 = ranges * ranges
    for _ in range(NOISE_ITERATIONS):
        res = points @ normal + d0
        inl = np.abs(res) < band
        if np.count_nonzero(inl) < 3:
            break
        # The spread from the residuals below the plane: nothing stands under a support, so they
        # are sensor noise alone, while the upper side also holds the objects' lowest points.
        lower = inl & (res < 0)
        ref = lower if np.count_nonzero(lower) >= 30 else inl
        s = 1.4826 * float(np.median(np.abs(res[ref]) / r2[ref]))
        new_band = np.clip(BAND_SIGMAS * s * r2, distance, MAX_BAND)
        if np.allclose(new_band, band, rtol=0.05, atol=1e-4):
            band = new_band
            break
        band = new_band
        inl = np.abs(res) < band
        if np.count_nonzero(inl) < 3:
            break
        p_in = points[inl]
        centre = p_in.mean(axis=0)
        refit = np.linalg.svd(p_in - centre, full_matrices=False)[2][2]
        normal = refit if refit @ normal >= 0 else -refit
        d0 = -float(normal @ centre)
    return np.concatenate([normal, [d0]]), band, s


def _judge(points, plane, band, s, ranges, viewpoint, up, min_fraction) -> tuple[str, np.ndarray]:
    """'' if `plane` is a support, else why not; and the plane with its normal oriented."""
    normal, d = plane[:3], float(plane[3])
    dist = points @ normal + d
    # Orientation: towards the camera; else along up; else towards the off-plane points.
    off = np.abs(dist) > 2 * band
    if viewpoint is not None:
        flip = normal @ viewpoint + d < 0
    elif up is not None:
        flip = normal @ up < 0
    else:
        flip = bool(np.count_nonzero(off)) and np.median(dist[off]) < 0
    if flip:
        normal, d, dist = -normal, -d, -dist
    plane = np.concatenate([normal, [d]])
    inl = np.abs(dist) < band
    n = len(points)
    if np.count_nonzero(inl) < max(3, min_fraction * n):
        return f"the best plane holds {np.count_nonzero(inl) / n:.0%} of the points (< {min_fraction:.0%})", plane
    noise = s * float(np.median(ranges[inl])) ** 2
    if noise > MAX_NOISE:
        return f"inlier spread {noise * 1000:.1f} mm is more than a depth sensor's", plane
    if np.mean(np.abs(dist[inl]) < 0.5 * band[inl]) < MIN_PEAKED:
        return "its inliers fill the band evenly (a cut through a curved surface, not a table)", plane
    if up is not None and normal @ up < np.cos(np.radians(MAX_TILT_DEG)):
        return f"its normal is {np.degrees(np.arccos(np.clip(normal @ up, -1, 1))):.0f} deg from up", plane
    if viewpoint is not None:
        to_cam = viewpoint - points[inl].mean(axis=0)
        cos = normal @ to_cam / max(np.linalg.norm(to_cam), 1e-12)
        if cos < np.cos(np.radians(MAX_VIEW_ANGLE_DEG)):
            return "it is seen edge-on (a wall, not a support)", plane
    if np.count_nonzero(off):
        below = np.flatnonzero(off & (dist < 0) & (dist > -BELOW_SLAB))
        if viewpoint is not None and len(below):
            # A point below a solid support is seen past its edge, never through it: only points
            # whose ray from the camera crosses the plane among its inliers count against it.

            rays = points[below] - viewpoint
            denom = rays @ normal
            t = np.where(np.abs(denom) > 1e-12, -(viewpoint @ normal + d) / np.where(denom == 0, 1, denom), np.inf)
            cross = viewpoint + t[:, None] * rays
            ok = np.isfinite(t) & (t > 0) & (t < 1)
            near = np.zeros(len(below), bool)
            if ok.any():
                dd, _ = cKDTree(points[inl]).query(cross[ok], distance_upper_bound=FOOTPRINT)
                near[np.flatnonzero(ok)] = np.isfinite(dd)
            below = below[near]
        if len(below) > MAX_BELOW_SHARE * np.count_nonzero(off):
            return f"{len(below) / np.count_nonzero(off):.0%} of the off-plane points lie just below it", plane
    return "", plane


def find_support_plane(points: np.ndarray, rng: np.random.Generator, distance: float, min_fraction: float,
                       viewpoint: np.ndarray | None = None, up: np.ndarray | None = None,
                       table_height: float | None = None) -> SupportPlane:
    """The plane the objects stand on among (N,3) `points` (metres, any frame), or a refusal.

    distance: m, the smallest inlier band (RANSAC's first band; the band grows with the
    estimated noise). min_fraction: share of the points the plane must hold.
    viewpoint: (3,) the camera position in the points' frame (None: unknown). up: (3,) the
    set-up's up axis in that frame (world +z when T_world_camera is known; None: unknown).
    table_height: the support's known height along `up` (needs `up`): only points within
    HEIGHT_BAND of it are fitted. RANSAC draws from `rng`.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    vp = None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64).reshape(3)
    up = None if up is None else np.asarray(up, dtype=np.float64).reshape(3) / np.linalg.norm(up)
    floor_up = up
    if floor_up is None and vp is not None and len(points):
        c = points.mean(axis=0)
        floor_up = (vp - c) / max(np.linalg.norm(vp - c), 1e-12)
    fitted = np.ones(len(points), bool)
    if table_height is not None and up is not None:
        fitted = np.abs(points @ up - table_height) < HEIGHT_BAND
    n_all = len(points)
    if np.count_nonzero(fitted) < MIN_POINTS:
        return _refuse(points, floor_up, distance, f"too few points ({np.count_nonzero(fitted)}) to fit a plane")
    ranges = np.ones(n_all) if vp is None else np.maximum(np.linalg.norm(points - vp, axis=1), 1e-3)
    remaining = fitted.copy()
    first_reason = ""
    accepted: list[tuple[np.ndarray, np.ndarray, float]] = []
    for k in range(MAX_HYPOTHESES):
        idx = np.flatnonzero(remaining)
        if len(idx) < MIN_POINTS:
            break
        # The first hypothesis is plain RANSAC (as GPD's table removal); later ones keep to the up axis.
        fit = fit_plane_ransac(points[idx], distance, rng, RANSAC_ITERATIONS, None if k == 0 else up,
                               MAX_TILT_DEG, RANSAC_EVAL_POINTS)
        if fit is None:
            break
        plane, band, s = _adapt_band(points[fitted], fit[0], ranges[fitted], distance)
        reason, plane = _judge(points[fitted], plane, band, s, ranges[fitted], vp, up,
                               min_fraction * np.count_nonzero(fitted) / n_all)
        full_band = np.full(n_all, distance)
        full_band[np.flatnonzero(fitted)] = band
        res = np.abs(points @ plane[:3] + plane[3])
        if not reason:
            accepted.append((plane, (res < full_band) & fitted, s))
        first_reason = first_reason or reason
        remaining &= res >= full_band
    if not accepted:
        return _refuse(points, floor_up, distance, first_reason or "no plane could be formed")
    # The largest support, unless a parallel one lies just below it (a bin's floor under the
    # top of a pile, which then stands on it): objects stand on the lowest.
    plane, inl, s = accepted[0]
    for other, other_inl, other_s in accepted[1:]:
        height = float(np.median(points[other_inl] @ plane[:3] + plane[3]))
        if other[:3] @ plane[:3] >= np.cos(np.radians(PARALLEL_DEG)) and -BELOW_SLAB < height < -2 * distance:
            plane, inl, s = other, other_inl, other_s
    noise = s * float(np.median(ranges[inl])) ** 2
    # Downstream takes one band: the one at the far end of the inliers' ranges.
    band_out = float(np.clip(BAND_SIGMAS * s * np.percentile(ranges[inl], 90) ** 2, distance, MAX_BAND))
    return SupportPlane(plane, plane, True, "", band_out, noise, float(np.count_nonzero(inl) / n_all), inl)


WORLD_FRAME_SEED = 0           # the world frame of a frame without T_world_camera is the same on every read
WORLD_FRAME_VOXEL = 0.003      # m, the depth is thinned to one point per voxel for the fit
OBJECT_MAX_HEIGHT = 0.3        # m, points this far above the plane at most are taken for objects


def world_frame_from_support(depth_m: np.ndarray, intrinsics, source: str = "camera.json"
                             ) -> tuple[np.ndarray, SupportPlane]:
    """(T_world_camera (4,4), the support plane in the world frame) for a depth image (H,W)
    metres with no extrinsics, from its support plane.

    World z is the plane's normal (towards the camera), the plane is z = 0, the origin lies on
    the plane under the centroid of the points above it (the objects; the plane's inliers'
    centroid when nothing stands on it), and world x is the camera's x axis projected onto the
    plane. The plane returned is that fit, in the world frame (z = 0), without its inliers (they
    index the fitted points, not a scene cloud). Raises InputError naming `source` when no support
    plane can be trusted.
    """
    points, _ = deproject(depth_m, intrinsics)
    points, _, _ = voxel_downsample(points, WORLD_FRAME_VOXEL)
    support = find_support_plane(points, np.random.default_rng(WORLD_FRAME_SEED), 0.005, 0.2, np.zeros(3))
    if not support.found:
        raise InputError(f"{source}: no T_world_camera, and no support plane to make a world frame from "
                         f"({support.reason}); give T_world_camera")
    n, d = support.plane[:3], float(support.plane[3])
    dist = points @ n + d
    above = (dist > 2 * support.band) & (dist < OBJECT_MAX_HEIGHT)
    # The median, not the mean: clutter at the edge of the view does not drag the origin off the objects.
    centre = np.median(points[above] if np.count_nonzero(above) >= 10 else points[support.inliers], axis=0)
    origin = centre - (centre @ n + d) * n
    x = np.array([1.0, 0.0, 0.0]) - n[0] * n
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - n[1] * n
    x /= np.linalg.norm(x)
    T_camera_world = np.eye(4)
    T_camera_world[:3, :3] = np.stack([x, np.cross(n, x), n], axis=1)
    T_camera_world[:3, 3] = origin
    return invert(T_camera_world), replace(support.transformed(invert(T_camera_world)), inliers=None)


def frame_in_world(frame):
    """The RGBDFrame with its T_world_camera; one read without extrinsics (world_from_support)
    gets the world frame of `world_frame_from_support` and its support plane (`world_support`;
    InputError when no plane can be trusted)."""
    if frame.T_world_camera is not None:
        return frame
    T, support = world_frame_from_support(frame.depth_m, frame.intrinsics, f"{frame.name or 'frame'}: camera.json")
    return replace(frame, T_world_camera=T, world_support=support)
