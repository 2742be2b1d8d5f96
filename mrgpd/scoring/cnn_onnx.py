"""The CNN scorer on ONNX Runtime (`runtime.backend: onnx`), without torch: the same images in
and the same probabilities out as cnn.CNNScorer (fp32).

The graph (written by mrgpd.scoring.cnn_export) is the BatchNorm-folded network and its sigmoid,
(N,C,S,S) float32 in [0,1] -> (N,) float32. The ONNX file is derived once from the .pt weights
into a cache (mrgpd.onnx_files: why one format is shipped and the other derived, where it is kept).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import onnx_files
from ..errors import InputError
from ..parallel import map_in_threads
from . import WEIGHTS_FORMAT

NETWORK = "scorer"
#: the export's version, in every derived file's name: raise it whenever the exported graph changes
EXPORT_VERSION = 1


def weights_structure(blob: dict) -> dict:
    """What the exported graph depends on in a scorer weights file's dict: its format,
    architecture, channels and image size; an InputError for another file."""
    sizes = ("channels", "image_size")
    if blob.get("format") != WEIGHTS_FORMAT or not all(isinstance(blob.get(k), int) for k in sizes):
        raise InputError(f"not an mrgpd scorer weights file (format is not {WEIGHTS_FORMAT})")
    return {"format": WEIGHTS_FORMAT, "arch": str(blob.get("arch")), "channels": int(blob["channels"]),
            "image_size": int(blob["image_size"])}


def derive_onnx(weights: str | Path) -> Path:
    """The cached ONNX file of the scorer weights file `weights`, made once where it is not there
    yet (onnx_files.derived_file: from the template of its structure; torch only to cut a
    template where none fits)."""
    def cut():
        try:  # lazy: torch, only for weights of a structure no template was cut for
            from .cnn_export import cut_template
        except ImportError as e:
            raise InputError(f"{weights}: no ONNX template fits these weights (their channels or image size), and "
                             f"cutting one needs torch ({e}): pip install 'mrgpd[train]' once") from None
        return cut_template(weights)

    return onnx_files.derived_file(NETWORK, weights, EXPORT_VERSION, {}, weights_structure, cut)


def float_images(images) -> np.ndarray:
    """uint8 (0..255) or float (0..1) images to float32 in [0,1], as cnn.to_float_batch."""
    a = np.asarray(images)
    if a.dtype == np.uint8:
        return a.astype(np.float32) * np.float32(1.0 / 255.0)
    return np.ascontiguousarray(a, np.float32)


class OnnxCNNScorer:
    """Scores grasp images with the CNN on ONNX Runtime (CPU, fp32), in batches.

    The arguments are CNNScorer's: precision auto or fp32 and device auto or cpu (what ONNX
    Runtime runs here); cpu_threads: intra-op threads of the session (0 = one); parallel: batches
    scored side by side in this many Python threads (ONNX Runtime releases the GIL; each batch is
    what it is when scored alone). `onnx_path`: an ONNX file exported from `weights` (export_onnx)
    instead of the cache's.
    """

    needs_images = True

    def __init__(self, weights: str | Path, precision: str = "auto", device: str = "auto", batch_size: int = 128,
                 cpu_threads: int = 0, parallel: int = 1, onnx_path: str | Path | None = None) -> None:
        if batch_size < 1:
            raise InputError(f"scoring.batch_size: expected a positive integer, got {batch_size}")
        onnx_files.check_cpu_fp32(precision, device)
        self.weights_path = Path(weights)
        if onnx_path is None:
            path = derive_onnx(self.weights_path)
            model = onnx_files.model_path(path, cached=True)
        else:
            path = Path(onnx_path)
            model = onnx_files.model_path(path, cached=False)
        self.onnx_path = path
        self.session = onnx_files.open_session(model, max(1, int(cpu_threads)), str(path), blocked_layout=True)
        meta = onnx_files.model_metadata(self.session, NETWORK, str(path))
        self.channels, self.image_size = int(meta["channels"]), int(meta["image_size"])
        self.precision, self.batch_size = "fp32", int(batch_size)
        self.parallel = max(1, int(parallel))

    def score(self, images, grasps=None, cloud=None) -> np.ndarray:
        """(N,) probabilities in [0, 1] for images (N, C, S, S), uint8 0..255 or float 0..1.

        grasps and cloud are accepted for the Scorer protocol and not used.
        """
        shape = tuple(np.shape(images))
        want = (self.channels, self.image_size, self.image_size)
        if len(shape) != 4 or shape[1:] != want:
            raise InputError(f"scorer {self.weights_path.name}: expected images (N,{want[0]},{want[1]},{want[2]}), "
                             f"got {shape}")
        n = shape[0]
        out = np.empty(n, np.float64)
        starts = range(0, n, self.batch_size)

        def batch(k: int) -> None:
            s = starts[k]
            x = float_images(images[s:s + self.batch_size])
            out[s:s + len(x)] = self.session.run(None, {"images": x})[0]

        map_in_threads(batch, len(starts), self.parallel)
        return out


__all__ = ["OnnxCNNScorer", "derive_onnx", "float_images", "EXPORT_VERSION"]
