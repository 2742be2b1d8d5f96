"""Our Mask R-CNN on ONNX Runtime (`runtime.backend: onnx`), without torch: the same frames in
and the same InstanceMasks out as MaskRCNNSegmenter (fp32).

The graph (written by mrgpd.segmentation.maskrcnn_export) is torchvision's inference from the
network input (C,H,W) float32 of any size, through the resize to fit segmentation.input_width x
input_height, the backbone, RPN, box head and mask head, to boxes (K,4) float32 in input pixels,
labels (K,) int64, scores (K,) float32 and the 28x28 mask probabilities (K,28,28) float32. Before
it, mrgpd.segmentation.inputs encodes the frame (numpy); after it, detections.paste_masks pastes
the masks at the frame's resolution and detections.masks_from_detections makes the InstanceMasks,
as the torch backend does. The ONNX file is derived once from the .pt weights into a cache
(mrgpd.onnx_files: why one format is shipped and the other derived, where the files are kept).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import onnx_files
from ..config import Config, SegmentationConfig
from ..errors import InputError
from ..types import InstanceMasks, RGBDFrame
from . import GENERIC_CLASS, SHIPPED_WEIGHTS, WEIGHTS_FORMAT
from .detections import masks_from_detections, paste_masks
from .inputs import check_mode, encode_input_array

NETWORK = "maskrcnn"
#: the export's version, in every derived file's name: raise it whenever the exported graph changes
EXPORT_VERSION = 1
#: the segmentation keys the traced graph holds as constants (the rest are numpy's, after it)
BAKED_KEYS = ("input_width", "input_height", "score_thresh", "nms_thresh", "max_detections", "rpn_pre_nms_top_n",
              "rpn_post_nms_top_n", "object_scores")


def baked_settings(seg: SegmentationConfig) -> dict:
    """The values of BAKED_KEYS in `seg`: what an exported graph is valid for."""
    return {k: getattr(seg, k) for k in BAKED_KEYS}


def weights_structure(blob: dict) -> dict:
    """What the exported graph depends on in a Mask R-CNN weights file's dict (besides the baked
    settings): its format, architecture and class names; an InputError for another file."""
    if blob.get("format") != WEIGHTS_FORMAT or not isinstance(blob.get("class_names"), list) \
            or not isinstance(blob.get("arch"), dict):
        raise InputError(f"not an mrgpd Mask R-CNN weights file (format is not {WEIGHTS_FORMAT})")
    return {"format": WEIGHTS_FORMAT, "arch": blob["arch"], "class_names": [str(c) for c in blob["class_names"]]}


def derive_onnx(weights: str | Path, seg: SegmentationConfig) -> Path:
    """The cached ONNX file of the Mask R-CNN weights file `weights` for `seg`'s baked settings,
    made once where it is not there yet (onnx_files.derived_file: from the template of its
    structure; torch only to cut a template where none fits)."""
    def cut():
        try:  # lazy: torch, only for weights of a structure no template was cut for
            from .maskrcnn_export import cut_template
        except ImportError as e:
            raise InputError(f"{weights}: no shipped ONNX template fits these weights and settings (other classes "
                             f"or architecture, or segmentation.{{{','.join(BAKED_KEYS)}}} changed), and cutting "
                             f"one needs torch ({e}): pip install 'mrgpd[train]' once") from None
        return cut_template(weights, seg)

    return onnx_files.derived_file(NETWORK, weights, EXPORT_VERSION, baked_settings(seg), weights_structure, cut)


class OnnxMaskRCNNSegmenter:
    """Instance segmentation with our Mask R-CNN on ONNX Runtime (CPU, fp32).

    `segment(frame)` -> InstanceMasks, masks (K,H,W) bool at the frame's resolution. `weights`:
    the .pt file the ONNX file is derived from (default segmentation.weights, else the shipped
    one); `onnx_path`: an ONNX file exported from it instead (export_onnx), not the cache's.
    Threads: runtime.threads.
    """

    def __init__(self, cfg: Config, weights: str | Path | None = None, onnx_path: str | Path | None = None) -> None:
        onnx_files.check_cpu_fp32(cfg.runtime.precision, cfg.runtime.device)
        self.cfg = cfg
        seg = cfg.segmentation
        cached = onnx_path is None
        path = derive_onnx(Path(weights or seg.weights or SHIPPED_WEIGHTS), seg) if cached else Path(onnx_path)
        model = onnx_files.model_path(path, cached=cached)
        self.onnx_path = path
        self.session = onnx_files.open_session(model, cfg.runtime.threads, str(path), blocked_layout=False,
                                               cached=cached)
        meta = onnx_files.model_metadata(self.session, NETWORK, str(path))
        baked = meta.get("settings", {})
        for key, value in baked_settings(seg).items():
            if baked.get(key) != value:
                raise InputError(f"{path}: exported with segmentation.{key}={baked.get(key)!r}, but the config says "
                                 f"{value!r} (export it again with this config, or leave onnx_path to the cache)")
        self.class_names = list(meta["class_names"])
        self.input_mode = check_mode(meta["input"])
        self.depth_normals = bool(meta["depth_normals"])
        self.depth_range = float(meta["depth_range"])
        if self.input_mode != check_mode(seg.input):
            raise InputError(f"{path}: these weights take segmentation.input={self.input_mode}, but the config says "
                             f"{seg.input} (set --set segmentation.input={self.input_mode}, or give weights trained "
                             f"on {seg.input})")

    @property
    def target_classes(self) -> list[str]:
        """The classes a target may name: all but the generic one."""
        return [c for c in self.class_names if c != GENERIC_CLASS]

    def _run(self, image: np.ndarray) -> InstanceMasks:
        """One network input (C,H,W) float32 to InstanceMasks at (H,W)."""
        boxes, labels, scores, probs = self.session.run(None, {"image": np.ascontiguousarray(image, np.float32)})
        seg = self.cfg.segmentation
        full = paste_masks(probs, boxes, image.shape[1], image.shape[2])
        return masks_from_detections(scores, labels, full, self.class_names, seg.mask_thresh, seg.exclusive_masks,
                                     seg.min_exclusive_fraction)

    def _input(self, frame: RGBDFrame) -> np.ndarray:
        return encode_input_array(frame.color, frame.depth_m, frame.intrinsics.K, self.input_mode,
                                  self.depth_normals, self.depth_range)

    def segment_batch(self, colors: list[np.ndarray]) -> list[InstanceMasks]:
        """Segment several (H,W,3) uint8 RGB images (a network of input rgb only), one at a time."""
        if colors and self.input_mode != "rgb":
            raise InputError(f"segment_batch: this network takes segmentation.input={self.input_mode}, "
                             "not colour images alone (use segment_frames)")
        return [self._run(encode_input_array(c, None, None, "rgb", False, self.depth_range)) for c in colors]

    def segment_frames(self, frames: list[RGBDFrame]) -> list[InstanceMasks]:
        """Segment several frames, each fed as the network's input mode asks."""
        return [self._run(self._input(f)) for f in frames]

    def segment(self, frame: RGBDFrame) -> InstanceMasks:
        return self._run(self._input(frame))


__all__ = ["OnnxMaskRCNNSegmenter", "derive_onnx", "baked_settings", "EXPORT_VERSION", "BAKED_KEYS"]
