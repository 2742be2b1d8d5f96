"""Our Mask R-CNN to an fp32 ONNX file, for the ONNX Runtime backend (maskrcnn_onnx).

torch's TorchScript exporter (`torch.onnx.export(..., dynamo=False)`, opset 17) traces
torchvision's own ONNX paths (resize, anchors, NMS, RoIAlign); the image's height and width stay
dynamic. Three changes to the network as the torch backend runs it, none to what it computes:

- weight standardisation (`segmentation.weight_std`) is folded into the convolutions' weights
  once (it depends on the weights alone), so the graph holds plain convolutions;
- the mask head and predictor run on the RoIs plus one zero RoI, dropped after: on an image
  with no detections the head's GroupNorm reshapes an empty batch to (0, 32, -1), which ONNX
  Runtime refuses (size 0 cannot infer -1), so an empty scene would be an error, not zero masks;
- the graph ends at the 28x28 mask probabilities, pasted at the frame's size in numpy
  (detections.paste_masks): torchvision's traced paste loop grows a full-image stack per mask.
"""
from __future__ import annotations

import json
import warnings
from io import BytesIO
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import nn

from ..config import SegmentationConfig
from ..io import atomic_write_bytes
from ..onnx_files import METADATA_KEY
from ..onnx_templates import make_template
from ..torch_utils import distinct_state, numpy_state
from . import SHIPPED_WEIGHTS
from .backbone import WSConv2d
from .inputs import channel_names
from .maskrcnn import full_arch, load_weights, maskrcnn_with_weights
from .maskrcnn_onnx import EXPORT_VERSION, NETWORK, baked_settings

OPSET = 17


def fold_weight_standardisation(module: nn.Module) -> nn.Module:
    """Replace every WSConv2d under `module` (in place) by a plain Conv2d holding its standardised
    weight (fp32, as WSConv2d.forward computes it): the same outputs, no per-call statistics."""
    for name, child in module.named_children():
        if isinstance(child, WSConv2d):
            w = child.weight.detach().float()
            var, mean = torch.var_mean(w, dim=(1, 2, 3), keepdim=True, unbiased=False)
            conv = nn.Conv2d(child.in_channels, child.out_channels, child.kernel_size, child.stride, child.padding,
                             child.dilation, child.groups, child.bias is not None, child.padding_mode)
            conv.weight = nn.Parameter(((w - mean) * torch.rsqrt(var + child.eps)).to(child.weight.dtype))
            if child.bias is not None:
                conv.bias = nn.Parameter(child.bias.detach().clone())
            setattr(module, name, conv)
        else:
            fold_weight_standardisation(child)
    return module


class PaddedMaskHead(nn.Module):
    """The mask head then the mask predictor on (K,C,14,14) RoI features and one zero RoI more,
    whose (1,classes,28,28) logits are dropped: (K,classes,28,28) for every K, 0 included."""

    def __init__(self, head: nn.Module, predictor: nn.Module) -> None:
        super().__init__()
        self.head, self.predictor = head, predictor

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.cat([x, x.new_zeros((1,) + tuple(x.shape[1:]))])
        return self.predictor(self.head(x))[:-1]


class ExportGraph(nn.Module):
    """The exported inference: image (C,H,W) float32 -> boxes (K,4) in input pixels, labels (K,)
    int64, scores (K,), mask probabilities (K,28,28) of each box's label (torchvision's MaskRCNN
    forward without the paste)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        model.roi_heads.mask_head = PaddedMaskHead(model.roi_heads.mask_head, model.roi_heads.mask_predictor)
        model.roi_heads.mask_predictor = nn.Identity()
        self.model = model

    def forward(self, image: torch.Tensor):
        m = self.model
        size = image.shape[-2:]
        images, _ = m.transform([image])
        features = m.backbone(images.tensors)
        proposals, _ = m.rpn(images, features)
        detections, _ = m.roi_heads(features, proposals, images.image_sizes)
        det = detections[0]
        probs = det.pop("masks")
        det = m.transform.postprocess([det], images.image_sizes, [(size[0], size[1])])[0]  # boxes to input pixels
        return det["boxes"], det["labels"], det["scores"], probs[:, 0]


def example_input(channels: int, height: int, width: int) -> torch.Tensor:
    """A fixed (channels,height,width) float32 image in [0,1] to trace with: smooth blobs over
    noise, seeded. The trace records operations, not values (torchvision's paths are written for
    it; the tests compare the graph with torch on real and empty scenes)."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:height, 0:width] / max(height, width)
    img = 0.5 + 0.05 * rng.standard_normal((channels, height, width))
    for _ in range(6):
        cy, cx, r = rng.uniform(0.1, 0.7), rng.uniform(0.1, 0.9), rng.uniform(0.03, 0.1)
        img += 0.4 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * r * r)) * rng.uniform(-1, 1, (channels, 1, 1))
    return torch.from_numpy(np.clip(img, 0, 1).astype(np.float32))


def export_model(payload: dict, seg: SegmentationConfig, where: str) -> onnx.ModelProto:
    """The fp32 ONNX model of a Mask R-CNN weights file's contents `payload` (maskrcnn.load_weights),
    with `seg`'s inference settings traced in (maskrcnn_onnx.BAKED_KEYS) and our metadata: class
    names, input mode, depth channels, settings. `where` names the weights in errors."""
    arch = full_arch(payload["arch"])
    model = maskrcnn_with_weights(len(payload["class_names"]) + 1, seg, payload["arch"], payload["state_dict"],
                                  where).eval()
    fold_weight_standardisation(model)
    graph = ExportGraph(model).eval()
    example = example_input(len(channel_names(arch["input"], arch["depth_normals"])), seg.input_height,
                            seg.input_width)
    buf = BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        # the tracer warns at every Python int and assertion of torchvision's code: known, not ours
        warnings.simplefilter("ignore")
        torch.onnx.export(graph, (example,), buf, dynamo=False, opset_version=OPSET, input_names=["image"],
                          output_names=["boxes", "labels", "scores", "masks"],
                          dynamic_axes={"image": {1: "height", 2: "width"}, "boxes": {0: "detections"},
                                        "labels": {0: "detections"}, "scores": {0: "detections"},
                                        "masks": {0: "detections"}})
    proto = onnx.load_from_string(buf.getvalue())
    meta = {"network": NETWORK, "version": EXPORT_VERSION, "class_names": list(payload["class_names"]),
            "input": arch["input"], "depth_normals": bool(arch["depth_normals"]),
            "depth_range": float(arch["depth_range"]), "settings": baked_settings(seg), "torch": torch.__version__}
    onnx.helper.set_model_props(proto, {METADATA_KEY: json.dumps(meta)})
    return proto


def export_onnx(weights_path: str | Path | None, out_path: str | Path, seg: SegmentationConfig | None = None) -> Path:
    """Write the fp32 ONNX file of the Mask R-CNN weights file `weights_path` (None: the shipped
    one) to `out_path` (atomically), as `export_model` makes it (default settings unless `seg`).
    Returns `out_path`."""
    path = Path(weights_path or SHIPPED_WEIGHTS)
    proto = export_model(load_weights(path), seg or SegmentationConfig(), str(path))
    out = Path(out_path)
    atomic_write_bytes(out, proto.SerializeToString())
    return out


def cut_template(weights_path: str | Path, seg: SegmentationConfig) -> onnx.ModelProto:
    """The ONNX template (mrgpd.onnx_templates) of the weights file's structure and `seg`'s baked
    settings: the model exported from its weights made distinct (torch_utils.distinct_state),
    cut to the graph and the map of its weights."""
    payload = load_weights(weights_path)
    payload["state_dict"] = distinct_state(payload["state_dict"])
    return make_template(export_model(payload, seg, str(weights_path)), numpy_state(payload["state_dict"]))


__all__ = ["export_onnx", "export_model", "cut_template", "fold_weight_standardisation", "PaddedMaskHead",
           "ExportGraph", "OPSET"]
