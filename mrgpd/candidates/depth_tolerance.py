"""Which grasps survive the depth camera's range scale error, executed as planned.

A depth camera's range error is largely one scale over the whole image (mrgpd.depth_scale's
model; the benchmark's "gamma" noise draws one factor per view, sd about 3 %): the true
scene is the observed one scaled about the camera centre c by some g in [1 - d, 1 + d].
Seen from a hand at position p, that is (to first order: the scene's own growth by g over
the hand's 10 cm is under 3 mm at d = 3 %) the hand moved to c + g (p - c), a shift of
(g - 1)(p - c) along the line of sight through the grasp: about 1.8 cm either way at 0.6 m
for 3 %, along the approach as well as across it.

A motion planner moves the hand to the pose exactly, with no contact to stop it. So a grasp
is *tolerant* when, for every scale in [1 - d, 1 + d] (in steps no longer than a finger's
thickness, so no obstacle thinner than a finger lies unseen between two checked positions),
(1) the open hand comes in along its approach and reaches the pose without touching the
observed scene or the table, and (2) its closing region, fully open, still holds
`min_points_closing` points of its target; optionally (`far_contacts`, for views no table
calibrated) (3) with the scene the whole fraction farther than measured, where the hand sits
shallowest on its target, one pad still meets `antipodal_min_contacts` observed points of the
target whose normals face it within the friction cone (GPD's half grasp; `faces_target`). On the
100 recorded test scenes without a table, 27 of the 34 chosen grasps that failed on the true
meshes were free but closed on no antipodal contact, most of them with the scene farther than
measured: the hand held the target's top face. The hand search pushes each hand forward to the
first contact, so a scene that is nearer than measured would meet the palm or the fingertips:
where the pose itself fails, it is backed off along its approach by half and then all of the
largest shift's part along the approach, and the first back-off that passes is the grasp
given (`backoff`).

The check is for the few best-scored candidates of each target (`tolerant_among_best`),
batched over all of them through the FCL collider.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..config import CandidatesConfig
from ..geometry import backed_off
from ..gripper import GripperGeometry
from ..parallel import map_in_threads, split_ranges
from ..types import GraspSet, ObjectCloud
from .antipodal import antipodal_test
from .collision import SceneCollider, boxes_below_plane
from .local_frame import ball_pairs_unordered


def range_scale_offsets(poses: np.ndarray, viewpoint: np.ndarray, fraction: float, step: float) -> np.ndarray:
    """(K,N,3) the shifts (g - 1)(p - c) of each grasp centre p (poses (N,4,4)) for range scales g
    about `viewpoint` c (3,) from 1 - `fraction` to 1 + `fraction`, g = 1 included, each grasp's
    in steps no longer than `step` metres (the shorter lists padded with their last, full shift,
    so that a verdict does not depend on the batch it came in). All in one frame, metres."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    shift = fraction * (poses[:, :3, 3] - np.asarray(viewpoint, dtype=np.float64).reshape(1, 3))
    steps = np.maximum(1, np.ceil(np.linalg.norm(shift, axis=1) / step)).astype(np.int64)
    k = np.arange(1, int(steps.max()) + 1)[:, None]
    factors = np.minimum(k, steps[None]) / steps[None]                                     # (S,N) in (0, 1]
    factors = np.concatenate([np.zeros((1, len(poses))), factors, -factors])
    return factors[:, :, None] * shift[None]


def guarded_overshoot(poses: np.ndarray, viewpoint: np.ndarray | None, fraction: float) -> np.ndarray:
    """(N,) m: how far past each pose (N,4,4) a guarded approach (one that stops at the first
    contact) should aim so that the fingers still reach the object when the true scene lies up
    to `fraction` farther along the line of sight from `viewpoint` (3,) than measured: the range
    shift's part along the approach, fraction (p - c).a, once for the shift and once for the
    back-off that may have taken the pose out of it (`backoff`). 0 where the approach runs
    towards the camera, and everywhere without a viewpoint. A plain Cartesian move goes to the
    pose itself; only a move that halts on contact may use this."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if viewpoint is None or len(poses) == 0:
        return np.zeros(len(poses))
    along = np.einsum("ni,ni->n", poses[:, :3, 3] - np.asarray(viewpoint, np.float64).reshape(1, 3), poses[:, :3, 2])
    return 2.0 * float(fraction) * np.maximum(along, 0.0)


def closing_region_counts(poses: np.ndarray, points: np.ndarray, gripper: GripperGeometry,
                          offsets: np.ndarray) -> np.ndarray:
    """(K,N) how many of `points` (M,3) lie in the fully open closing region of each pose
    (N,4,4) moved by each of `offsets` (K,N,3), in the poses' frame.

    One neighbour query per pose serves every offset: the points are taken into the grasp
    frame once, and each offset moves the box there."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    offsets = np.asarray(offsets, np.float64)
    K, N = offsets.shape[:2]
    if N == 0 or len(points) == 0:
        return np.zeros((K, N), np.int64)
    tree = cKDTree(points)
    half = gripper.closing_region_half_extents()
    reach = float(np.linalg.norm(half)) + float(np.linalg.norm(offsets, axis=2).max())
    owner, idx = ball_pairs_unordered(tree, poses[:, :3, 3], reach)  # counted only: any order
    R = poses[:, :3, :3]
    local = np.einsum("pij,pi->pj", R[owner], points[idx] - poses[owner, :3, 3])  # R^T (p - t)
    offsets_local = np.einsum("nij,kni->knj", R, offsets)                           # R^T offset
    counts = np.empty((K, N), np.int64)
    for k in range(K):  # K is a handful of shifts
        inside = np.all(np.abs(local - offsets_local[k, owner]) <= half, axis=1)
        counts[k] = np.bincount(owner[inside], minlength=N)
    return counts


def holds_target(poses: np.ndarray, target_ids: np.ndarray, points: dict[int, np.ndarray], gripper: GripperGeometry,
                 offsets: np.ndarray, min_points: int) -> np.ndarray:
    """(N,) True where the fully open closing region of each pose (N,4,4), moved by each of
    `offsets` (K,N,3), holds at least `min_points` of its target's points (`points`: instance id
    -> (M,3); a target not among them holds nothing). All in one frame, metres."""
    held = np.zeros(len(poses), bool)
    for iid, pts in points.items():
        sel = np.flatnonzero(target_ids == iid)
        if len(sel):
            held[sel] = (closing_region_counts(poses[sel], pts, gripper, offsets[:, sel]) >= min_points).all(axis=0)
    return held


def faces_target(poses: np.ndarray, target_ids: np.ndarray, objects: dict[int, ObjectCloud], gripper: GripperGeometry,
                 cfg: CandidatesConfig) -> np.ndarray:
    """(N,) True where, at each pose (N,4,4), at least one pad meets cfg.antipodal_min_contacts
    observed points of its target (`objects`: instance id -> cloud with normals) whose normals
    face that pad within cfg.friction_deg (mrgpd.candidates.antipodal: a half or a full grasp on
    what the view saw). A target without normals is not judged (True). One frame, metres."""
    out = np.zeros(len(poses), bool)
    for iid in np.unique(target_ids):
        sel = np.flatnonzero(target_ids == iid)
        o = objects.get(int(iid))
        if o is None or len(o.points) == 0:
            continue
        if o.normals is None:
            out[sel] = True
            continue
        res = antipodal_test(poses[sel], np.asarray(o.points, np.float64), np.asarray(o.normals, np.float64), gripper,
                             cfg.friction_deg, cfg.antipodal_min_contacts, cfg.contact_thresh)
        out[sel] = (res.left >= cfg.antipodal_min_contacts) | (res.right >= cfg.antipodal_min_contacts)
    return out


BACKOFF_LEVELS = 2   # back-offs tried after the pose itself: half and all of the shift along the approach


def top_grade(far_contacts: bool) -> int:
    """The highest grade depth_tolerant gives: 2 with the far-scene contacts' test, else 1."""
    return 2 if far_contacts else 1


def depth_tolerant(grasps: GraspSet, objects: list[ObjectCloud], collider: SceneCollider, viewpoint: np.ndarray,
                   gripper: GripperGeometry, cfg: CandidatesConfig, fraction: float,
                   far_contacts: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """((N,) int8 grade, (N,) m back-off): whether each grasp, at its pose or backed off along its
    approach, passes the first two tests of the module docstring at every range scale in
    [1 - fraction, 1 + fraction] about `viewpoint` (3,) (grade 1), and, with `far_contacts`, the
    third too (grade 2; 0: neither), its target being the object cloud with its instance id (a
    grasp whose target is not among `objects` is not tolerant); and the back-off (m) that gave its
    grade (0 where none did). One pass gives both grades: a grade-1 grasp is backed off further
    only in search of grade 2. All inputs in one frame, metres."""
    n = len(grasps)
    grade, backoff = np.zeros(n, np.int8), np.zeros(n)
    if n == 0:
        return grade, backoff
    top = top_grade(far_contacts)
    poses = np.asarray(grasps.poses, dtype=np.float64)
    offsets = range_scale_offsets(poses, viewpoint, fraction, gripper.finger_thickness)  # (K,N,3)
    K = len(offsets)
    # The largest shift's part along the approach (towards the palm when the scene is nearer).
    along = np.abs(np.einsum("knj,nj->kn", offsets, poses[:, :3, 2])).max(axis=0)
    points = {o.instance_id: np.asarray(o.points, np.float64) for o in objects if len(o.points)}
    clouds = {o.instance_id: o for o in objects}
    for level in range(BACKOFF_LEVELS + 1):
        rows = np.flatnonzero((grade < top) & np.isin(grasps.instance_ids, list(points)))
        if level > 0:
            rows = rows[along[rows] > 0]
        if len(rows) == 0:
            break
        b = along[rows] * level / BACKOFF_LEVELS
        moved = backed_off(poses[rows], b)
        held = holds_target(moved, grasps.instance_ids[rows], points, gripper, offsets[:, rows], cfg.min_points_closing)
        # The collision check, the costly part, only for the grasps that still hold their target.
        sel = np.flatnonzero(held)
        if len(sel):
            shifted = np.tile(moved[sel], (K, 1, 1))                                       # copy k at rows k*R..
            shifted[:, :3, 3] += offsets[:, rows[sel]].reshape(-1, 3)
            free = collider.approach_free(shifted, gripper, cfg.approach_distance).reshape(K, len(sel))
            held[sel] = free.all(axis=0)
        got = held.astype(np.int8)
        if far_contacts and held.any():   # the hand moved towards the camera: the scene farther than measured
            sel = np.flatnonzero(held)
            far = moved[sel].copy()
            far[:, :3, 3] += offsets[-1, rows[sel]]   # range_scale_offsets' last row: -fraction (p - c)
            got[sel[faces_target(far, grasps.instance_ids[rows[sel]], clouds, gripper, cfg)]] = 2
        better = got > grade[rows]
        grade[rows[better]] = got[better]
        backoff[rows[better]] = b[better]
    return grade, backoff


def tolerant_among_best(grasps: GraspSet, objects: list[ObjectCloud], collider: SceneCollider,
                        viewpoint: np.ndarray | None, gripper: GripperGeometry, cfg: CandidatesConfig,
                        fraction: float | None = None, threads: int = 1,
                        far_contacts: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """((N,) int8 grade, (N,) m): depth_tolerant's grade of grasps among each target's
    cfg.depth_tolerance_top_k best-scored ones, such that the best-scored grasp of each grade
    of every target that has one is graded, and each one's back-off along its approach; all 0
    when the range scale error `fraction` (default cfg.depth_tolerance) is 0 or there is no
    viewpoint. `far_contacts`: grade 2 for depth_tolerant's third test.

    A target's grasps are checked best first in widening rank blocks (4, 12, top_k), stopping
    at the first block that holds one of the top grade: the grasps chosen are the ones a check
    of all top_k would choose, at a fraction of its cost. Grasps left unchecked are 0. `threads`
    parts of a block are checked side by side (each verdict depends on its grasp alone)."""
    n = len(grasps)
    grade, backoff = np.zeros(n, np.int8), np.zeros(n)
    fraction = cfg.depth_tolerance if fraction is None else fraction
    if n == 0 or fraction <= 0.0 or viewpoint is None:
        return grade, backoff
    top = top_grade(far_contacts)
    order = np.lexsort((-grasps.scores, grasps.instance_ids))   # by target, best first within each
    ids_sorted = grasps.instance_ids[order]
    first = np.r_[0, np.flatnonzero(np.diff(ids_sorted)) + 1]
    target_of = np.repeat(np.arange(len(first)), np.diff(np.r_[first, n]))
    rank = np.arange(n) - first[target_of]
    open_target = np.ones(len(first), bool)
    lo = 0
    for hi in sorted({min(b, cfg.depth_tolerance_top_k) for b in (4, 12, cfg.depth_tolerance_top_k)}):
        block = (rank >= lo) & (rank < hi) & open_target[target_of]
        if block.any():
            rows = order[block]
            parts = split_ranges(len(rows), threads, min_part=8)
            verdicts = map_in_threads(lambda j: depth_tolerant(grasps[rows[parts[j][0]:parts[j][1]]], objects, collider,
                                                               viewpoint, gripper, cfg, fraction, far_contacts),
                                      len(parts), threads)
            grade[rows] = np.concatenate([v[0] for v in verdicts])
            backoff[rows] = np.concatenate([v[1] for v in verdicts])
            found = np.zeros(len(first), bool)
            found[target_of[block][grade[rows] >= top]] = True
            open_target &= ~found
        lo = hi
    return grade, backoff


def clear_of_table(grasps: GraspSet, objects: list[ObjectCloud], table_plane: np.ndarray | None,
                   viewpoint: np.ndarray | None, gripper: GripperGeometry, cfg: CandidatesConfig,
                   fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """((N,) bool, (N,) m): whether each grasp's open hand, at its pose or backed off along its
    approach (as `depth_tolerant` backs off), stays above `table_plane` (4,) at every range scale
    in [1 - fraction, 1 + fraction] about `viewpoint` while its closing region, at the pose given,
    still holds `min_points_closing` points of its target; and the back-off that does. The table
    part of the tolerance test, a half-space test cheap enough for every candidate: the fallback
    for a target none of whose best grasps is tolerant, so that no hand given goes into the table
    and none is backed off its object. All True (no back-off) without a plane, a viewpoint or a
    fraction."""
    n = len(grasps)
    clear, backoff = np.zeros(n, bool), np.zeros(n)
    if n == 0 or table_plane is None or viewpoint is None or fraction <= 0.0:
        return np.ones(n, bool), backoff
    points = {o.instance_id: np.asarray(o.points, np.float64) for o in objects if len(o.points)}
    poses = np.asarray(grasps.poses, dtype=np.float64)
    offsets = range_scale_offsets(poses, viewpoint, fraction, gripper.finger_thickness)   # (K,N,3)
    along = np.abs(np.einsum("knj,nj->kn", offsets, poses[:, :3, 2])).max(axis=0)
    for level in range(BACKOFF_LEVELS + 1):
        rows = np.flatnonzero(~clear)
        if len(rows) == 0:
            break
        b = along[rows] * level / BACKOFF_LEVELS
        moved = backed_off(poses[rows], b)
        shifted = moved[None].repeat(len(offsets), axis=0)
        shifted[:, :, :3, 3] += offsets[:, rows]
        below = boxes_below_plane(shifted.reshape(-1, 4, 4), gripper, table_plane).reshape(len(offsets), len(rows))
        ok = ~below.any(axis=0)
        if level > 0:  # the pose itself was found holding its target; a backed-off one must still
            ok &= holds_target(moved, grasps.instance_ids[rows], points, gripper, np.zeros((1, len(rows), 3)),
                               cfg.min_points_closing)
        clear[rows[ok]] = True
        backoff[rows[ok]] = b[ok]
    return clear, backoff
