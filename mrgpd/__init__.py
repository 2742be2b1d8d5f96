"""mrgpd: MR-GPD grasp detection (Mask R-CNN segmentation + Grasp Pose Detection + screening)."""

__version__ = "0.1.0"
