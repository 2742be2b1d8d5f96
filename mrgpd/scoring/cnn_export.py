"""The CNN scorer to an fp32 ONNX file, for the ONNX Runtime backend (cnn_onnx).

The graph is the network as the torch backend runs it (cnn.fused_for_inference: each BatchNorm
folded into its convolution) followed by the sigmoid: images (N,C,S,S) float32 in [0,1] ->
probabilities (N,) float32, N dynamic. Exported with torch's TorchScript exporter, opset 17.
"""
from __future__ import annotations

import json
import warnings
from io import BytesIO
from pathlib import Path

import onnx
import torch
from torch import nn

from ..io import atomic_write_bytes
from ..onnx_files import METADATA_KEY
from ..onnx_templates import make_template
from ..torch_utils import distinct_state, numpy_state
from .cnn import fused_for_inference, load_net
from .cnn_onnx import EXPORT_VERSION, NETWORK

OPSET = 17


class ProbabilityGraph(nn.Module):
    """(N,C,S,S) images -> (N,) probabilities: the fused network's logits through a sigmoid."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(images))


def export_model(net: nn.Module) -> onnx.ModelProto:
    """The fp32 ONNX model of a scorer network (cnn.LeNetScorerNet, eval mode), BatchNorm folded,
    with our metadata (channels, image size)."""
    fused = fused_for_inference(net).to(memory_format=torch.contiguous_format).eval()
    graph = ProbabilityGraph(fused).eval()
    example = torch.zeros(2, net.channels, net.image_size, net.image_size)
    buf = BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation notice
        torch.onnx.export(graph, (example,), buf, dynamo=False, opset_version=OPSET, input_names=["images"],
                          output_names=["probabilities"],
                          dynamic_axes={"images": {0: "batch"}, "probabilities": {0: "batch"}})
    proto = onnx.load_from_string(buf.getvalue())
    meta = {"network": NETWORK, "version": EXPORT_VERSION, "channels": int(net.channels),
            "image_size": int(net.image_size), "torch": torch.__version__}
    onnx.helper.set_model_props(proto, {METADATA_KEY: json.dumps(meta)})
    return proto


def export_onnx(weights_path: str | Path, out_path: str | Path) -> Path:
    """Write the fp32 ONNX file of the scorer weights file `weights_path` to `out_path`
    (atomically), as `export_model` makes it. Returns `out_path`."""
    net, _ = load_net(weights_path)
    out = Path(out_path)
    atomic_write_bytes(out, export_model(net).SerializeToString())
    return out


def cut_template(weights_path: str | Path) -> onnx.ModelProto:
    """The ONNX template (mrgpd.onnx_templates) of the weights file's structure: the model exported
    from its weights made distinct (torch_utils.distinct_state), cut to the graph and its weight map."""
    net, _ = load_net(weights_path)
    net.load_state_dict(distinct_state(net.state_dict()))
    return make_template(export_model(net.eval()), numpy_state(net.state_dict()))


__all__ = ["export_onnx", "export_model", "cut_template", "ProbabilityGraph", "OPSET"]
