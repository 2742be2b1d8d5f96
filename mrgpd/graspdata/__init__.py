"""Grasp-label data for the scorer, made in the simulator and judged on the true meshes.

Above sim and eval (it renders scenes and judges grasps on their ground truth); the scorer
(mrgpd.scoring) only reads what it writes.
"""
from .generate import SceneSamples, agreement, depth_scale_of_view, label_on_ground_truth, make_scene, scene_samples
from .shards import ShardWriter, write_summary

__all__ = ["SceneSamples", "agreement", "depth_scale_of_view", "label_on_ground_truth", "make_scene",
           "scene_samples", "ShardWriter", "write_summary"]
