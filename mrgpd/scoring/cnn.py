"""The CNN grasp scorer: a small LeNet-like network on GPD's grasp images.

GPD's LeNet (conv 20 - pool - conv 50 - pool - fc 500) costs about 10 ms per image on a CPU
core and 7 MB in fp16. This one keeps LeNet's shape (conv, pool, conv, pool, fully connected)
with a strided first convolution and a third small conv stage, about 7 M multiply-adds and
0.2 M parameters per 15x60x60 image, so 1,400 candidates take a fraction of a second and the
fp16 weights are well under 1 MB.

Weights file (torch.save, loadable with weights_only=True):
    {"format": "mrgpd-scorer-1", "arch": "lenet", "channels": C, "image_size": S,
     "state_dict": {name: fp16 tensor}, "meta": {training notes and held-out metrics}}
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from ..errors import InputError
from ..parallel import map_in_threads
from ..torch_utils import autocast, fp16_state, fp32_state, load_file, pick_device, resolve_precision, save_atomic
from . import WEIGHTS_DIR, WEIGHTS_FORMAT, default_weights_path  # noqa: F401  (torch-free there; from here too)


class LeNetScorerNet(nn.Module):
    """(B, C, S, S) float images in [0, 1] -> (B,) logits of "this grasp succeeds"."""

    def __init__(self, channels: int = 15, image_size: int = 60) -> None:
        super().__init__()
        self.channels, self.image_size = channels, image_size
        self.features = nn.Sequential(
            nn.Conv2d(channels, 24, 5, stride=2, padding=2), nn.BatchNorm2d(24), nn.ReLU(inplace=True),
            nn.MaxPool2d(2),
            nn.Conv2d(24, 48, 3, padding=1), nn.BatchNorm2d(48), nn.ReLU(inplace=True),
            nn.MaxPool2d(2),
            nn.Conv2d(48, 64, 3, padding=1), nn.BatchNorm2d(64), nn.ReLU(inplace=True),
            nn.MaxPool2d(2),
        )
        with torch.no_grad():
            n_flat = self.features(torch.zeros(1, channels, image_size, image_size)).numel()
        self.classifier = nn.Sequential(
            nn.Flatten(), nn.Linear(n_flat, 128), nn.ReLU(inplace=True), nn.Dropout(0.3), nn.Linear(128, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.classifier(self.features(x)).squeeze(1)


def to_float_batch(images: np.ndarray | torch.Tensor, device: torch.device,
                   channels_last: bool = False, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """uint8 (0..255) or float (0..1) images to a `dtype` tensor on `device` (optionally NHWC in
    memory). Under bf16 autocast pass dtype=torch.bfloat16: the first convolution would cast
    to it anyway, and writing half the bytes is faster (same scores)."""
    t = torch.from_numpy(np.ascontiguousarray(images)) if isinstance(images, np.ndarray) else images
    t = t.to(device, non_blocking=True)
    if channels_last:   # reorder while still 1 byte per value
        t = t.contiguous(memory_format=torch.channels_last)
    if t.dtype == torch.uint8:
        return t.to(dtype).mul_(1.0 / 255.0)
    return t.to(dtype)


def fused_for_inference(net: LeNetScorerNet) -> nn.Module:
    """A copy of `net` for inference: each BatchNorm folded into the conv before it, NHWC memory
    format (oneDNN's fast path for bf16 on CPU). Same outputs as net.eval()."""
    net = copy.deepcopy(net).eval()
    layers = list(net.features)
    fused: list[nn.Module] = []
    i = 0
    while i < len(layers):
        if isinstance(layers[i], nn.Conv2d) and i + 1 < len(layers) and isinstance(layers[i + 1], nn.BatchNorm2d):
            fused.append(fuse_conv_bn_eval(layers[i], layers[i + 1]))
            i += 2
        else:
            fused.append(layers[i])
            i += 1
    net.features = nn.Sequential(*fused)
    return net.to(memory_format=torch.channels_last)


def save_weights(path: str | Path, net: LeNetScorerNet, meta: dict[str, Any] | None = None) -> Path:
    """Write the network's weights in fp16 (the shipped format)."""
    return save_atomic({"format": WEIGHTS_FORMAT, "arch": "lenet", "channels": net.channels,
                        "image_size": net.image_size, "state_dict": fp16_state(net.state_dict()),
                        "meta": meta or {}}, path)


def load_net(path: str | Path) -> tuple[LeNetScorerNet, dict]:
    """A network (fp32, eval mode) from a weights file; the file's dict is returned beside it."""
    blob = load_file(path, WEIGHTS_FORMAT, "scorer weights", "train them with `mrgpd train-scorer`")
    net = LeNetScorerNet(int(blob["channels"]), int(blob["image_size"]))
    net.load_state_dict(fp32_state(blob["state_dict"]))
    net.eval()
    return net, blob


class CNNScorer:
    """Scores grasp images with the LeNet-like network; batched, bf16 autocast on CPU or CUDA.

    precision: 'bf16' (autocast), 'fp32' or 'auto' (bf16 where native).  device: 'auto', 'cpu' or 'cuda'.
    cpu_threads: torch threads while scoring on CPU (restored afterwards; 0 = leave as is).
    parallel: CPU batches scored side by side in this many Python threads (torch releases
    the GIL), each batch the same as when scored alone: the same scores.
    """

    needs_images = True

    def __init__(self, weights: str | Path, precision: str = "auto", device: str = "auto",
                 batch_size: int = 128, cpu_threads: int = 0, parallel: int = 1) -> None:
        if batch_size < 1:
            raise InputError(f"scoring.batch_size: expected a positive integer, got {batch_size}")
        self.device = pick_device(device)
        precision = resolve_precision(precision, self.device)
        net, blob = load_net(weights)
        self.net = fused_for_inference(net).to(self.device)
        self.weights_path = Path(weights)
        self.meta = blob.get("meta", {})
        self.channels, self.image_size = self.net.channels, self.net.image_size
        self.precision, self.batch_size = precision, int(batch_size)
        self.cpu_threads = int(cpu_threads)
        self.parallel = max(1, int(parallel))

    def score(self, images: np.ndarray | torch.Tensor, grasps=None, cloud=None) -> np.ndarray:
        """(N,) probabilities in [0, 1] for images (N, C, S, S), uint8 0..255 or float 0..1.

        grasps and cloud are accepted for the Scorer protocol and not used.
        """
        shape = tuple(images.shape)
        want = (self.channels, self.image_size, self.image_size)
        if len(shape) != 4 or shape[1:] != want:
            raise InputError(f"scorer {self.weights_path.name}: expected images (N,{want[0]},{want[1]},{want[2]}), "
                             f"got {shape}")
        n = shape[0]
        if n == 0:
            return np.zeros(0, np.float64)
        out = np.empty(n, np.float64)
        threads = torch.get_num_threads()
        set_threads = self.device.type == "cpu" and self.cpu_threads > 0 and self.cpu_threads != threads
        dtype = torch.bfloat16 if self.precision == "bf16" else torch.float32
        starts = range(0, n, self.batch_size)

        def batch(k: int) -> None:
            s = starts[k]
            # inference mode and autocast are per thread: entered in each
            with torch.inference_mode(), autocast(self.device, self.precision):
                x = to_float_batch(images[s:s + self.batch_size], self.device, channels_last=True, dtype=dtype)
                out[s:s + len(x)] = torch.sigmoid(self.net(x).float()).cpu().numpy()

        if set_threads:
            torch.set_num_threads(self.cpu_threads)
        try:
            map_in_threads(batch, len(starts), self.parallel if self.device.type == "cpu" else 1)
        finally:
            if set_threads:
                torch.set_num_threads(threads)
        return out
