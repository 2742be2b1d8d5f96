"""The antipodal-heuristic scorer: the baseline the CNN must beat.

It scores each grasp on the observed cloud alone, with GPD's antipodal test
(mrgpd.candidates.antipodal): contacts on both pads whose normals (oriented
towards the camera, i.e. outward on what the camera sees) lie inside the friction
cone. A partial view often shows one side of an object only, which is exactly
where a learned scorer has the advantage.
"""
from __future__ import annotations

import numpy as np

from ..candidates.antipodal import antipodal_test
from ..errors import InputError
from ..gripper import GripperGeometry
from ..types import GraspSet, ObjectCloud


class AntipodalHeuristicScorer:
    """score(images, grasps, cloud) -> (N,) in [0, 1]: the antipodal quality / 2 on `cloud`
    (an `ObjectCloud` with normals, in the grasps' frame).

    Antipodal grasps score at least 0.5; among them and among the rest, more contact
    support and better normal alignment score higher. `images` is not used.
    """

    needs_images = False

    def __init__(self, gripper: GripperGeometry, friction_deg: float = 20.0, min_contacts: int = 6,
                 contact_thresh: float = 0.003) -> None:
        self.gripper = gripper
        self.friction_deg, self.min_contacts, self.contact_thresh = friction_deg, min_contacts, contact_thresh

    def score(self, images=None, grasps: GraspSet | None = None, cloud: ObjectCloud | None = None) -> np.ndarray:
        if grasps is None or cloud is None:
            raise InputError("antipodal scorer: needs the grasps and the observed cloud (scoring.kind=antipodal)")
        if len(grasps) == 0:
            return np.zeros(0, np.float64)
        if cloud.normals is None:
            raise InputError("antipodal scorer: the cloud has no normals; estimate them first")
        points = np.asarray(cloud.points, dtype=np.float64)
        normals = np.asarray(cloud.normals, dtype=np.float64)
        if normals.shape != points.shape:
            raise InputError(f"antipodal scorer: normals shape {normals.shape} does not match points {points.shape}")
        ok = np.all(np.isfinite(points), axis=1) & np.all(np.isfinite(normals), axis=1)
        res = antipodal_test(grasps.poses, points[ok], normals[ok], self.gripper, self.friction_deg,
                             self.min_contacts, self.contact_thresh)
        return np.clip(res.quality() / 2.0, 0.0, 1.0)
