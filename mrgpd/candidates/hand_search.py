"""GPD's hand search (candidate/hand_search + finger_hand), vectorised.

For every sample frame and every rotation about its curvature axis (see hand_frames:
GPD's fan, narrowed to approaches the camera could see along or that come straight
down onto the table, and split between two axes on flat patches), the open hand is
slid across the closing direction (finger placements) with its fingertips
`init_bite` past the sample; a placement is kept when its fingers and palm are free
of points, then the hand is pushed forward along the approach in `approach_step`
steps until a finger or the palm would touch a point or the table, and the closing
region between the fingers must hold at least `min_points_closing` points, reaching
at least `min_grasp_depth` in from the fingertips (a fingertip pinch of an edge slips,
and the sensor's depth error can take the whole edge out of the hand), or
`min_grasp_depth_at_table` where the table stopped the push (a flat object). The
width is the extent of those points along the closing direction; the hand is
re-centred on them when its fingers stay free there.

All hypotheses (samples x orientations x placements) are evaluated at once with
numpy over (point, placement) arrays reduced per hypothesis; samples go in chunks
only to bound memory. Every observed point is a ball of `cfg.point_radius`, as in
the FCL check that follows (mrgpd.candidates.collision).

Hypothesis frame: origin at the sample, columns (X, Y, Z) = (axis, closing,
approach), Z = -(cos t * normal + sin t * binormal), Y = cos t * binormal - sin t * normal.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..config import CandidatesConfig
from ..gripper import GripperGeometry
from .local_frame import LocalFrames, ball_pairs_grouped

_INF = np.float32(np.inf)
_SLACK = 1e-6  # m: the depth cut-offs that skip points err this much towards visiting them


@dataclass(frozen=True)
class HandSearchResult:
    """Hands found: poses (M,4,4) `T_frame_grasp` (docs/FORMATS.md, "Frames"), widths (M,) m,
    sample (M,) index into the frames, orientation (M,) index, closing_points (M,) count."""

    poses: np.ndarray
    widths: np.ndarray
    sample: np.ndarray
    orientation: np.ndarray
    closing_points: np.ndarray

    @classmethod
    def empty(cls) -> "HandSearchResult":
        return cls(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))

    def __len__(self) -> int:
        return len(self.widths)


@dataclass(frozen=True)
class HandFrames:
    """The frames hands are rotated in: F rows of (origin, normal, binormal, axis), each (F,3),
    with `angles` (F,O) about the axis and `angle_ok` (F,O); `sample` (F,) the sample's row."""

    origins: np.ndarray
    normal: np.ndarray
    binormal: np.ndarray
    axis: np.ndarray
    angles: np.ndarray
    angle_ok: np.ndarray
    sample: np.ndarray

    def __len__(self) -> int:
        return len(self.origins)

    def subset(self, keep) -> "HandFrames":
        return HandFrames(*(getattr(self, f)[keep] for f in
                            ("origins", "normal", "binormal", "axis", "angles", "angle_ok", "sample")))


def _cone_interval(n, b, direction, cone_deg):
    """Angles t in [-90, 90] deg whose approach Z(t) = -(cos t n + sin t b) lies within
    `cone_deg` of `direction` (R,3, unit): (lo, hi, reach), each (R,).

    The cosine of Z(t) with the direction is A cos(t - t*), so the cone is
    |t - t*| <= arccos(cos(cone) / A); `reach` is False where no angle qualifies.
    """
    nv, bv = np.einsum("ij,ij->i", n, direction), np.einsum("ij,ij->i", b, direction)
    A = np.hypot(nv, bv)
    t_star = np.arctan2(-bv, -nv)
    cos_c = np.cos(np.deg2rad(cone_deg))
    half = np.arccos(np.clip(cos_c / np.maximum(A, 1e-12), -1.0, 1.0))
    lo = np.maximum(t_star - half, -np.pi / 2)
    hi = np.minimum(t_star + half, np.pi / 2)
    reach = (A > cos_c) & (hi > lo)
    return np.where(reach, lo, 0.0), np.where(reach, hi, 0.0), reach


def hand_frames(frames: LocalFrames, num_orientations: int, viewpoint: np.ndarray | None = None,
                approach_cone_deg: float = 180.0, table_plane: np.ndarray | None = None,
                topdown_cone_deg: float = 0.0) -> HandFrames:
    """Rotations to try at each sample.

    Curved samples: num_orientations angles about the curvature axis. Flat samples (see
    LocalFrames.flat): half about the axis and half about the binormal, since either may
    run along the face's edges. Without a viewpoint the angles are GPD's, over [-90, 90)
    degrees from the inward normal. With one, they are spread evenly over the part of that
    range whose approach lies within `approach_cone_deg` of the camera's line of sight to
    the sample: a hand approaching from where the camera could not see would push its
    fingers into unseen geometry. With a `table_plane` (normal towards the camera) the
    angles whose approach lies within `topdown_cone_deg` of straight down onto the table are
    admitted too (the union of the two ranges): an oblique camera would otherwise rule out
    the top-down grasps that clutter needs most. Rows with no such angle are dropped.
    """
    O = num_orientations
    flat = frames.flat
    rows = np.concatenate([np.arange(len(frames)), np.flatnonzero(flat)])
    second = np.r_[np.zeros(len(frames), bool), np.ones(int(flat.sum()), bool)]
    order = np.argsort(rows, kind="stable")  # a sample's two frames side by side: one neighbour query
    rows, second = rows[order], second[order]
    n = frames.normal[rows]
    b = np.where(second[:, None], -frames.axis[rows], frames.binormal[rows])
    a = np.where(second[:, None], frames.binormal[rows], frames.axis[rows])
    count = np.where(flat[rows], max(O // 2, 1), O)
    k = np.arange(O)[None, :]
    ok = k < count[:, None]
    if viewpoint is None or approach_cone_deg >= 180.0:
        lo = np.full(len(rows), -np.pi / 2)
        angles = lo[:, None] + k * (np.pi / count[:, None])
    else:
        v = frames.origins[rows] - np.asarray(viewpoint, dtype=np.float64)
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
        lo1, hi1, reach1 = _cone_interval(n, b, v, approach_cone_deg)
        if table_plane is not None and topdown_cone_deg > 0.0:
            down = np.broadcast_to(-np.asarray(table_plane[:3], dtype=np.float64), n.shape)
            lo2, hi2, reach2 = _cone_interval(n, b, down, topdown_cone_deg)
        else:
            lo2 = hi2 = np.zeros(len(rows))
            reach2 = np.zeros(len(rows), bool)
        # Union of [lo1, hi1] and [lo2, hi2] as a first interval and a disjoint remainder;
        # the angles are spread evenly over their total length.
        first_is_1 = ~reach2 | (reach1 & (lo1 <= lo2))
        a_lo, a_hi = np.where(first_is_1, lo1, lo2), np.where(first_is_1, hi1, hi2)
        b_lo, b_hi = np.where(first_is_1, lo2, lo1), np.where(first_is_1, hi2, hi1)
        both = reach1 & reach2
        a_hi = np.where(both & (b_lo <= a_hi), np.maximum(a_hi, b_hi), a_hi)
        b_len = np.where(both & (b_lo > a_hi), b_hi - b_lo, 0.0)
        a_len = a_hi - a_lo
        s = (k + 0.5) * ((a_len + b_len) / count)[:, None]
        angles = np.where(s < a_len[:, None], a_lo[:, None] + s, b_lo[:, None] + (s - a_len[:, None]))
        ok &= (reach1 | reach2)[:, None]
    keep = ok.any(axis=1) & frames.valid[rows]
    return HandFrames(frames.origins[rows], n, b, a, angles, ok, rows).subset(keep)


def hypothesis_rotations(frames: HandFrames) -> np.ndarray:
    """(F,O,3,3) rotations with columns (X, Y, Z) = (axis, closing, approach) per frame and angle."""
    c, s = np.cos(frames.angles)[:, :, None], np.sin(frames.angles)[:, :, None]
    n, b = frames.normal[:, None, :], frames.binormal[:, None, :]
    Z = -(c * n + s * b)
    Y = c * b - s * n
    X = np.cross(Y, Z)
    return np.stack([X, Y, Z], axis=-1)


def search_radius(gripper: GripperGeometry, cfg: CandidatesConfig) -> float:
    """Radius (m) around a sample that holds every point any hand hypothesis can touch."""
    r = cfg.point_radius
    W, ft, fd, pd = gripper.max_width, gripper.finger_thickness, gripper.finger_depth, gripper.palm_depth
    y = W + ft + r
    z = max(gripper.finger_depth + r, fd + pd - cfg.init_bite + r)
    x = max(gripper.palm_height, gripper.hand_height) / 2 + r
    return float(np.sqrt(x * x + y * y + z * z))


def _table_limit(plane, origins, R, centres_y, cfg, gripper):
    """Largest fingertip depth t (H,P) keeping fingers and palm `table_clearance` above the plane;
    -inf where even t = init_bite is too low. origins (H,3), R (H,3,3), centres_y (H,P)."""
    if plane is None:
        return np.full(centres_y.shape, np.inf)
    nt, d0 = plane[:3], plane[3]
    ds = (origins @ nt + d0)[:, None]
    k = np.einsum("hij,i->hj", R, nt)  # plane normal in hypothesis coordinates (H,3)
    kx, ky, kz = k[:, 0:1], k[:, 1:2], k[:, 2:3]
    W, ft, fd, pd = gripper.max_width, gripper.finger_thickness, gripper.finger_depth, gripper.palm_depth
    boxes = [  # (centre y offset from placement, centre z at t = 0, half extents)
        (-(W / 2 + ft / 2), -fd / 2, (gripper.hand_height / 2, ft / 2, fd / 2)),
        (+(W / 2 + ft / 2), -fd / 2, (gripper.hand_height / 2, ft / 2, fd / 2)),
        (0.0, -fd - pd / 2, (gripper.palm_height / 2, W / 2 + ft, pd / 2)),
    ]
    limit = np.full(centres_y.shape, np.inf)
    for off_y, cz, (hx, hy, hz) in boxes:  # three boxes, each vectorised over all hypotheses
        m0 = ds + ky * (centres_y + off_y) + kz * cz - np.abs(kx) * hx - np.abs(ky) * hy - np.abs(kz) * hz
        m0 = m0 - cfg.table_clearance
        with np.errstate(divide="ignore", invalid="ignore"):
            lim = np.where(kz < 0, m0 / -kz, np.where(m0 + kz * cfg.init_bite >= 0, np.inf, -np.inf))
        limit = np.minimum(limit, lim)
    return limit


def hand_search(frames: LocalFrames, points: np.ndarray, gripper: GripperGeometry, cfg: CandidatesConfig,
                tree: cKDTree | None = None, table_plane: np.ndarray | None = None,
                viewpoint: np.ndarray | None = None, chunk: int = 96) -> HandSearchResult:
    """Hands around each valid frame against the obstacle `points` (N,3), same frame as the frames.

    table_plane: (4,) plane the hand must stay above (see sampling.find_table_plane) or None.
    viewpoint: (3,) camera position, for the approach cone (see hand_frames), or None.
    Returns at most one hand per (frame, orientation), like GPD.
    """
    hf = hand_frames(frames, cfg.num_orientations, viewpoint, cfg.approach_cone_deg, table_plane,
                     cfg.topdown_cone_deg)
    if len(hf) == 0 or len(points) == 0:
        return HandSearchResult.empty()
    tree = cKDTree(points) if tree is None else tree
    radius = search_radius(gripper, cfg)
    parts = []
    for start in range(0, len(hf), chunk):  # chunks bound memory; each chunk is fully vectorised
        sel = np.arange(start, min(start + chunk, len(hf)))
        res = _search_chunk(hf.subset(sel), points, tree, radius, gripper, cfg, table_plane)
        if len(res):
            parts.append(dataclasses.replace(res, sample=hf.sample[sel[res.sample]]))
    if not parts:
        return HandSearchResult.empty()
    return HandSearchResult(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                              ("poses", "widths", "sample", "orientation", "closing_points")))


def _segments(seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Starts of the runs of equal values in the sorted `seg` (L,) and the value of each run."""
    starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
    return starts, seg[starts]


@dataclass
class _HandPoints:
    """The points one chunk's hypotheses can touch, in hypothesis coordinates, grouped by
    hypothesis: y (L,) and z (L,) float32, in_slab (L,) |x| within the fingers' half height,
    seg (L,) the row of each point's hypothesis in `hyp` (H,) (hypothesis id h = angle * S + frame)."""

    y: np.ndarray
    z: np.ndarray
    in_slab: np.ndarray
    seg: np.ndarray
    hyp: np.ndarray


def _crop(frames: HandFrames, points, tree, radius, gripper, cfg) -> _HandPoints | None:
    """Step 1, crop: the obstacle points within reach of any hand at each frame, turned into
    each of its hypotheses' coordinates and cut to the hand's box (None: no point)."""
    S, O = len(frames), frames.angles.shape[1]
    r = cfg.point_radius
    W, ft, fd, pd = gripper.max_width, gripper.finger_thickness, gripper.finger_depth, gripper.palm_depth
    t0 = cfg.init_bite
    # One neighbour query per sample; a flat sample's two frames share it.
    uniq, first_row, inv = np.unique(frames.sample, return_index=True, return_inverse=True)
    # Grouped by sample; within a sample any order: every reduction below is a count, min, max or any.
    owner_u, idx_u = ball_pairs_grouped(tree, frames.origins[first_row], radius)
    n_u = np.bincount(owner_u, minlength=len(uniq))
    start_u = np.concatenate([[0], np.cumsum(n_u)[:-1]])
    lengths = n_u[inv]
    owner = np.repeat(np.arange(S), lengths)
    idx = idx_u[np.repeat(start_u[inv] - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
                + np.arange(int(lengths.sum()))]
    d = points[idx] - frames.origins[owner]
    x = np.einsum("ij,ij->i", d, frames.axis[owner])
    keep = np.abs(x) <= gripper.palm_height / 2 + r  # X is the rotation axis: one crop for all angles
    owner, d, x = owner[keep], d[keep], x[keep]
    if len(owner) == 0:
        return None
    u = np.einsum("ij,ij->i", d, frames.normal[owner])
    v = np.einsum("ij,ij->i", d, frames.binormal[owner])
    # Angle-major (O,Lp) layout, hypothesis h = angle * S + sample: the pairs come grouped by
    # sample, so each hypothesis's points form one contiguous run of the flattened arrays.
    cos_t, sin_t = np.cos(frames.angles).T[:, owner], np.sin(frames.angles).T[:, owner]
    z_all = (-(u[None, :] * cos_t + v[None, :] * sin_t)).astype(np.float32)
    y_all = (v[None, :] * cos_t - u[None, :] * sin_t).astype(np.float32)
    del cos_t, sin_t
    m = frames.angle_ok.T[:, owner]
    m &= np.abs(y_all) <= W + ft + r
    m &= z_all >= t0 - fd - pd - r
    m &= z_all <= fd + r
    # Points per hypothesis (O,S): one pass over the mask, summed over each sample's pairs.
    sample_starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    counts = np.zeros((O, S), np.int64)
    counts[:, owner[sample_starts]] = np.add.reduceat(m, sample_starts, axis=1, dtype=np.int64)
    counts = counts.ravel()
    hyp = np.flatnonzero(counts)              # (H,) hypothesis ids that have points
    if len(hyp) == 0:
        return None
    yy, zz = y_all[m], z_all[m]
    xs = np.broadcast_to(np.abs(x) <= gripper.hand_height / 2 + r, m.shape)[m]
    seg = np.repeat(np.arange(len(hyp)), counts[hyp])
    return _HandPoints(yy, zz, xs, seg, hyp)


def _collision_and_contact(hp: _HandPoints, cy, gripper, cfg):
    """Steps 2 and 3a, collision and where the push meets a point, per (hypothesis, placement):
    blocked (H,P), a finger or the palm holds a point with the fingertips at init_bite; and
    contact (H,P) float64, the fingertip depth at which the push first touches a point (inf: none
    before the fingers' full length, where the push ends anyway; also inf for hypotheses blocked
    at every placement, which no step after uses). As GPD's finger_hand, over
    the (placement, point) pairs, but each pass only over the points that can matter to it: a
    point blocks only inside the hand's volume at init_bite, and stops the push only where it
    lies ahead of a finger (in the fingers' slab) or of the palm by less than the finger length
    (a contact at or beyond it changes nothing: the push is capped there, _push)."""
    H = len(hp.hyp)
    P = len(cy)
    r = cfg.point_radius
    W, ft, fd, pd = gripper.max_width, gripper.finger_thickness, gripper.finger_depth, gripper.palm_depth
    t0 = cfg.init_bite
    yy, zz, xs, seg = hp.y, hp.z, hp.in_slab, hp.seg
    a_in, a_out = np.float32(W / 2 - r), np.float32(W / 2 + ft + r)
    blocked0 = np.zeros((P, H), bool)
    lim = np.full((P, H), _INF)
    # Blocking at the start (fingertips at t0): the palm's volume, any slab; the fingers', theirs.
    z_fing0 = (zz >= t0 - fd - r) & (zz <= t0 + r) & xs
    z_palm0 = (zz >= t0 - fd - pd - r) & (zz <= t0 - fd + r)
    sel = np.flatnonzero(z_fing0 | z_palm0)
    if len(sel):
        st, rows = _segments(seg[sel])
        ady = np.abs(yy[sel][None, :] - cy[:, None])
        lo = np.where(z_palm0[sel], np.float32(-1.0), a_in)  # the palm spans the fingers' gap, a finger not
        blk = (ady <= a_out) & (ady >= lo[None, :])
        blocked0[:, rows] = np.logical_or.reduceat(blk, st, axis=1)
        del ady, blk
    # The push: fingertip depth at first contact, a finger's (zz - r, points past the tips) or
    # the palm's (zz + fd - r, points past its face); only those below the finger length count
    # (the cut-offs 1 um generous: a stop within float32 rounding of the cap is computed as
    # before), and only for hypotheses with a placement free at the start.
    finger_stop = xs & (zz > t0 + r) & (zz < fd + r + _SLACK)
    palm_stop = (zz > t0 - fd + r) & (zz < r + _SLACK)
    free = ~blocked0.all(axis=0)
    sel = np.flatnonzero((finger_stop | palm_stop) & free[seg])
    if len(sel):
        st, rows = _segments(seg[sel])
        ady = np.abs(yy[sel][None, :] - cy[:, None])
        fing = finger_stop[sel]  # the two ranges of depth do not overlap: one kind of stop per point
        lo = np.where(fing, a_in, np.float32(-1.0))
        stop_at = np.where(fing, zz[sel] - np.float32(r), zz[sel] + np.float32(fd - r))
        stop = np.where((ady <= a_out) & (ady >= lo[None, :]), stop_at[None, :], _INF)
        lim[:, rows] = np.minimum.reduceat(stop, st, axis=1)
    return blocked0.T, lim.T.astype(np.float64)


def _push(blocked, contact, origins, R, cy, table_plane, gripper, cfg):
    """Step 3b, push: the fingertip depth (H,P) float32 each free placement reaches, in whole
    approach steps from init_bite, stopped by the first point, the finger length or the table;
    with `ok` (H,P), free at the start and able to reach init_bite, and `at_table` (H,P), the
    table (not a point) ended the push."""
    t0, step, fd = cfg.init_bite, cfg.approach_step, gripper.finger_depth
    lim = np.minimum(contact, fd)
    lim_table = _table_limit(table_plane, origins, R, np.broadcast_to(cy, lim.shape), cfg, gripper)
    at_table = lim_table < lim  # the table, not a point, ends the push
    lim = np.minimum(lim, lim_table)
    ok = ~blocked & (lim >= t0)
    t_fin = np.where(ok, t0 + np.floor((lim - t0) / step + 1e-9) * step, t0).astype(np.float32)
    return t_fin, ok, at_table


def _closing_region(hp: _HandPoints, cy, t_fin, ok, gripper, cfg):
    """Step 4, closing region: per (hypothesis, placement) (H,P), the points between the fingers
    once pushed: their count, their y extent (y_lo, y_hi) and the one nearest the palm (z_lo),
    where `ok` (H,P) (free, and the push reached init_bite); elsewhere 0, inf, -inf, inf. Only
    the points of hypotheses with such a placement are visited (in clutter about a third), and
    of those, the ones in the fingers' slab within the depths a push can reach."""
    H, P = t_fin.shape
    r = cfg.point_radius
    W, fd = gripper.max_width, gripper.finger_depth
    a_in = np.float32(W / 2 - r)
    n_close = np.zeros((H, P), np.int64)
    y_lo = np.full((H, P), _INF)
    y_hi = np.full((H, P), -_INF)
    z_lo = np.full((H, P), _INF)  # the closing point nearest the palm: how deep the object sits in the hand
    zz = hp.z
    # t_fin lies in [init_bite, finger_depth]: the region [t_fin - fd, t_fin] within [t0 - fd, fd].
    live = ok.any(axis=1)
    sel = np.flatnonzero(hp.in_slab & live[hp.seg] & (zz >= cfg.init_bite - fd - _SLACK) & (zz <= fd + _SLACK))
    if len(sel):
        st, rows = _segments(hp.seg[sel])
        ys, zs = hp.y[sel][None, :], zz[sel][None, :]
        tf = t_fin.T[:, hp.seg[sel]]  # (P,L) fingertip depth of each point's hypothesis
        close = np.abs(ys - cy[:, None]) < a_in
        close &= zs >= tf - np.float32(fd)
        close &= zs <= tf
        del tf
        n_close[rows] = np.add.reduceat(close, st, axis=1, dtype=np.int64).T
        y_lo[rows] = np.minimum.reduceat(np.where(close, ys, _INF), st, axis=1).T
        y_hi[rows] = np.maximum.reduceat(np.where(close, ys, -_INF), st, axis=1).T
        z_lo[rows] = np.minimum.reduceat(np.where(close, zs, _INF), st, axis=1).T
    return n_close, y_lo, y_hi, z_lo


def _pick(ok, y_lo, y_hi, cy):
    """Step 5, pick: one placement per hypothesis, the feasible one best centred on its closing
    points. Returns the hypothesis rows that have one and, for them, the placement index and the
    closing points' mid y."""
    with np.errstate(invalid="ignore"):  # inf - inf where a placement holds no closing point: not ok
        mid = (y_lo + y_hi) / 2
    off = np.where(ok, np.abs(mid - cy[None, :]), np.inf)
    best = np.argmin(off, axis=1)
    has = np.isfinite(off[np.arange(len(ok)), best])
    rows = np.flatnonzero(has)
    best = best[rows]
    return rows, best, mid[rows, best].astype(np.float64)


def _recentre(hp: _HandPoints, rows, mid_best, t_best, c_best, origins, R, table_plane, gripper, cfg):
    """Step 6, re-centre: (M,) the hand's y in its hypothesis frame, moved onto the closing
    points' middle where fingers, palm and table stay free there, else its placement's."""
    r = cfg.point_radius
    W, ft, fd, pd = gripper.max_width, gripper.finger_thickness, gripper.finger_depth, gripper.palm_depth
    yy, zz, xs, seg = hp.y, hp.z, hp.in_slab, hp.seg
    sub = np.full(len(hp.hyp), -1)
    sub[rows] = np.arange(len(rows))
    pick = sub[seg] >= 0
    ps = sub[seg[pick]]
    ady_c = np.abs(yy[pick] - mid_best[ps])
    zc, tc = zz[pick], t_best[ps]
    hit = (((ady_c >= W / 2 - r) & (ady_c <= W / 2 + ft + r) & xs[pick] & (zc >= tc - fd - r) & (zc <= tc + r))
           | ((ady_c <= W / 2 + ft + r) & (zc >= tc - fd - pd - r) & (zc <= tc - fd + r)))
    moved_hit = np.bincount(ps, weights=hit, minlength=len(rows)) > 0
    table_ok = _table_limit(table_plane, origins, R, mid_best[:, None], cfg, gripper)[:, 0] >= t_best
    recentre = ~moved_hit & table_ok
    return np.where(recentre, mid_best, c_best)


def _search_chunk(frames: HandFrames, points, tree, radius, gripper, cfg, table_plane) -> HandSearchResult:
    """GPD's hand search on one chunk of frames, step by step (crop, collision, push, closing
    region, pick, re-centre); `sample` indexes the chunk's frames."""
    S, P = len(frames), cfg.num_finger_placements
    W, fd = gripper.max_width, gripper.finger_depth
    hp = _crop(frames, points, tree, radius, gripper, cfg)
    if hp is None:
        return HandSearchResult.empty()
    # (P,L) layout: each placement's row is contiguous, so the per-hypothesis reductions
    # (reduceat along axis 1) run over contiguous memory.
    cy = np.linspace(-W / 2, W / 2, P + 2)[1:-1].astype(np.float32)  # placements (P,)
    blocked, contact = _collision_and_contact(hp, cy, gripper, cfg)

    s_idx, o_idx = hp.hyp % S, hp.hyp // S
    R = hypothesis_rotations(frames)[s_idx, o_idx]  # (H,3,3)
    origins = frames.origins[s_idx]
    t_fin, ok, at_table = _push(blocked, contact, origins, R, cy, table_plane, gripper, cfg)

    n_close, y_lo, y_hi, z_lo = _closing_region(hp, cy, t_fin, ok, gripper, cfg)
    ok &= n_close >= cfg.min_points_closing
    depth_in_hand = t_fin - z_lo
    ok &= (depth_in_hand >= cfg.min_grasp_depth) | (at_table & (depth_in_hand >= cfg.min_grasp_depth_at_table))
    if not np.any(ok):
        return HandSearchResult.empty()

    rows, best, mid_best = _pick(ok, y_lo, y_hi, cy)
    c_best = cy[best].astype(np.float64)
    t_best = t_fin[rows, best].astype(np.float64)
    width = np.clip((y_hi - y_lo)[rows, best].astype(np.float64), gripper.min_width, W)
    y_c = _recentre(hp, rows, mid_best, t_best, c_best, origins[rows], R[rows], table_plane, gripper, cfg)

    Rr = R[rows]
    T = np.zeros((len(rows), 4, 4))
    T[:, :3, :3] = Rr
    T[:, :3, 3] = origins[rows] + Rr[:, :, 1] * y_c[:, None] + Rr[:, :, 2] * (t_best - fd / 2)[:, None]
    T[:, 3, 3] = 1.0
    return HandSearchResult(T, width, s_idx[rows], o_idx[rows], n_close[rows, best].astype(np.int64))
