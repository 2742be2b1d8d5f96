"""Grasp descriptors: GPD's multi-view grasp images (see grasp_images)."""
from .grasp_images import GraspImageDescriber, grasp_images, grasp_images_for, image_volume

__all__ = ["GraspImageDescriber", "grasp_images", "grasp_images_for", "image_volume"]
