"""The pipeline's last step: segmentation-based screening of the candidates, then the best one
per target, depth-tolerant ones first (MR-GPD's screening; the depth-tolerance check of
mrgpd.candidates.depth_tolerance decides which are preferred)."""
from __future__ import annotations

import numpy as np

from ..candidates.collision import SceneCollider
from ..candidates.depth_tolerance import clear_of_table, tolerant_among_best, top_grade
from ..config import CandidatesConfig, ScreeningConfig
from ..geometry import backed_off
from ..gripper import GripperGeometry
from ..types import GraspSet, InstanceMasks, ObjectCloud
from .screen import assign_nearest_object, label_points, screen_candidates, select_best_per_target


class GraspSelector:
    """Screens candidates against the instance masks (cfg.enabled; else, and for point clouds
    without masks, each candidate goes to its nearest object) and picks each target's best.
    `candidates`: the approach corridor swept by the fingers and the depth-tolerance settings."""

    def __init__(self, cfg: ScreeningConfig, candidates: CandidatesConfig, gripper: GripperGeometry,
                 threads: int = 1) -> None:
        self.cfg, self.candidates, self.gripper, self.threads = cfg, candidates, gripper, max(1, threads)

    def screen(self, grasps: GraspSet, scene: ObjectCloud, masks: InstanceMasks | None,
               objects: list[ObjectCloud]) -> GraspSet:
        """The candidates that pass screening, each with its target's instance id."""
        if self.cfg.enabled and masks is not None:
            ids = label_points(scene.pixel_index, masks)
            res = screen_candidates(grasps, scene.points, ids, self.gripper, self.cfg,
                                    self.candidates.approach_distance, threads=self.threads)
            return grasps[res.keep]
        return assign_nearest_object(grasps, objects)  # the ablation, and clouds without masks

    def select(self, scored: GraspSet, objects: list[ObjectCloud], collider: SceneCollider,
               viewpoint: np.ndarray | None, fraction: float | None = None,
               wide_fraction: float | None = None, far_contacts: bool = False) -> tuple[GraspSet, np.ndarray]:
        """(best grasp per target, best first; (T,) bool: depth-tolerant) from scored candidates.
        `viewpoint`: where range errors run along (None: no depth-tolerance check); `fraction`:
        the range scale error checked either way (default candidates.depth_tolerance);
        `wide_fraction` a wider one checked first where it is larger (default
        candidates.depth_tolerance_wide; the pipeline gives 0 for a calibrated view). Each
        target's grasp is its best one tolerant at the wide fraction, else its best tolerant one,
        else its best one whose hand clears the table at every scale checked, else its best; given
        at the pose that passed (backed off along its approach where it had to be). `far_contacts`:
        the tolerant ones that also pass the half-grasp test with the scene farther than measured
        (mrgpd.candidates.depth_tolerance; the pipeline asks it for views no table calibrated) come
        before those tolerant without it at the same fraction. Targets are ranked by that
        preference, then by score."""
        fraction = self.candidates.depth_tolerance if fraction is None else fraction
        wide_fraction = self.candidates.depth_tolerance_wide if wide_fraction is None else wide_fraction
        # The wide fraction before the plain one, the plain one only for the targets the wide one
        # left without a tolerant grasp; at each, the grasps that also pass the far-scene contacts
        # (grade 2, where asked) before those that do not (a target none of whose grasps passes
        # that test keeps a collision-free tolerant one, ranked below the targets that have one).
        fractions = (wide_fraction, fraction) if wide_fraction > fraction else (fraction,)
        grades = top_grade(far_contacts)
        tier, backoff = np.zeros(len(scored), np.int64), np.zeros(len(scored))
        for level, f in enumerate(fractions):
            rest = np.flatnonzero(~np.isin(scored.instance_ids, scored.instance_ids[tier > 0]))
            if len(rest) == 0:
                break
            grade, b = tolerant_among_best(scored[rest], objects, collider, viewpoint, self.gripper, self.candidates, f,
                                           threads=self.threads, far_contacts=far_contacts)
            ok = grade > 0
            tier[rest[ok]] = 1 + (len(fractions) - 1 - level) * grades + grade[ok]
            backoff[rest[ok]] = b[ok]
        tolerant = tier > 0
        clear, clear_backoff = clear_of_table(scored, objects, collider.table_plane, viewpoint, self.gripper,
                                              self.candidates, fraction)
        backoff = np.where(tolerant, backoff, np.where(clear, clear_backoff, 0.0))
        if np.any(backoff > 0):
            scored = GraspSet(backed_off(scored.poses, backoff), scored.widths, scored.scores, scored.instance_ids,
                              scored.frame)
        best, best_tier = select_best_per_target(scored, prefer=np.where(tolerant, tier, clear.astype(np.int64)))
        return best, best_tier >= 2
