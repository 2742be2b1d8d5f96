"""Segmentation-based screening of grasp candidates (MR-GPD's third step)."""
from .screen import ScreeningResult, assign_nearest_object, label_points, screen_candidates, select_best_per_target
from .select import GraspSelector

__all__ = ["GraspSelector", "ScreeningResult", "assign_nearest_object", "label_points", "screen_candidates",
           "select_best_per_target"]
