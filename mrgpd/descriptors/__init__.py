"""Grasp descriptors: GPD's multi-view grasp images (see grasp_images)."""
from .grasp_images import grasp_images, grasp_images_for, image_volume

__all__ = ["grasp_images", "grasp_images_for", "image_volume"]
