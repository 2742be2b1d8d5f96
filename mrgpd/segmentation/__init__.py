"""Instance segmentation: the "MR" of MR-GPD.

A `Segmenter` turns an `RGBDFrame` into `InstanceMasks` at the frame's own
resolution. Three kinds (`cfg.segmentation.kind`):

- ``maskrcnn``: our Mask R-CNN on a pre-activation ResNet-50 + FPN (colour, depth or both:
  ``segmentation.input``);
- ``oracle``: the simulator's ground truth (`frame.instances` + `frame.objects`);
- ``geometric``: table-plane removal and Euclidean clustering of the depth cloud
  (no colour, no classes: every instance is labelled "object").
"""
from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

from ..config import Config
from ..errors import InputError
from ..types import InstanceMasks, RGBDFrame
from .geometric import GeometricSegmenter
from .oracle import OracleSegmenter

SEGMENTER_KINDS = ("maskrcnn", "oracle", "geometric")
#: the generic class: every shape not of a named class is trained as it; targets name the others
GENERIC_CLASS = "object"
#: the shipped Mask R-CNN weights (here, not in maskrcnn.py: the ONNX Runtime backend needs the path without torch)
SHIPPED_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "maskrcnn_preact50.pt"
#: the 'format' field of our Mask R-CNN weights files (torch-free here too, for the same reason)
WEIGHTS_FORMAT = "mrgpd-maskrcnn-preact50-v1"


@runtime_checkable
class Segmenter(Protocol):
    def segment(self, frame: RGBDFrame) -> InstanceMasks:
        """Masks (K,H,W) bool at the frame's resolution, ids >= 1, labels, scores."""
        ...


def load_segmenter(cfg: Config, kind: str | None = None) -> Segmenter:
    """The segmenter named by `kind` (default `cfg.segmentation.kind`), models loaded once."""
    kind = kind or cfg.segmentation.kind
    if kind == "maskrcnn" and cfg.runtime.backend == "onnx":
        from .maskrcnn_onnx import OnnxMaskRCNNSegmenter  # lazy: onnxruntime, only for this backend

        return OnnxMaskRCNNSegmenter(cfg)
    if kind == "maskrcnn":
        from .maskrcnn import MaskRCNNSegmenter  # lazy: torch (4 s), only for this segmenter

        return MaskRCNNSegmenter(cfg)
    if kind == "oracle":
        return OracleSegmenter()
    if kind == "geometric":
        return GeometricSegmenter(cfg)
    raise InputError(f"segmentation.kind: expected one of {', '.join(SEGMENTER_KINDS)}, got {kind!r}")


__all__ = ["Segmenter", "load_segmenter", "SEGMENTER_KINDS", "GENERIC_CLASS", "SHIPPED_WEIGHTS"]
