"""Grasp scoring: the `Scorer` protocol, the CNN scorer and the antipodal heuristic.

`load_scorer(cfg)` gives the CNN with the weights shipped in mrgpd/weights/ (or
`cfg.scoring.weights`), or the antipodal heuristic when `cfg.scoring.kind` is
"antipodal". A scorer with `needs_images = False` lets the pipeline skip the
grasp images.
"""
from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import InputError
from ..gripper import GripperGeometry
from .heuristic import AntipodalHeuristicScorer

#: the shipped scorer weights (here, not in cnn.py: the ONNX Runtime backend needs the path without torch)
WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
#: the 'format' field of our scorer weights files (torch-free here too)
WEIGHTS_FORMAT = "mrgpd-scorer-1"


def default_weights_path(channels: int) -> Path:
    """The shipped weights for `channels`-channel images."""
    return WEIGHTS_DIR / f"scorer_lenet{channels}.pt"


@runtime_checkable
class Scorer(Protocol):
    """Scores grasps; higher is better, in [0, 1].

    score(images, grasps=None, cloud=None) -> (N,) float64, where images are (N, C, S, S)
    grasp images (uint8 0..255 or float 0..1), grasps the N grasps (`GraspSet`) they
    describe, cloud the observed `ObjectCloud` (points and normals in the grasps' frame).
    Each scorer uses what it needs; an empty batch gives an empty array.
    """

    needs_images: bool

    def score(self, images, grasps=None, cloud=None) -> np.ndarray: ...


def load_scorer(cfg) -> Scorer:
    """The scorer `cfg.scoring.kind` names ('cnn' or 'antipodal'), configured from `cfg` (a Config)."""
    kind = cfg.scoring.kind
    if kind == "cnn":
        path = cfg.scoring.weights or default_weights_path(cfg.descriptors.channels)
        if cfg.runtime.backend == "onnx":
            from .cnn_onnx import OnnxCNNScorer  # lazy: onnxruntime, only for this backend

            scorer = OnnxCNNScorer(path, cfg.runtime.precision, cfg.runtime.device, cfg.scoring.batch_size,
                                   cfg.scoring.cpu_threads, parallel=cfg.runtime.threads)
        else:
            from .cnn import CNNScorer  # lazy: torch (4 s), only for this scorer

            scorer = CNNScorer(path, cfg.runtime.precision, cfg.runtime.device, cfg.scoring.batch_size,
                               cfg.scoring.cpu_threads, parallel=cfg.runtime.threads)
        if scorer.channels != cfg.descriptors.channels or scorer.image_size != cfg.descriptors.image_size:
            raise InputError(f"{path}: weights are for {scorer.channels}-channel {scorer.image_size}px images, "
                             f"but descriptors.channels={cfg.descriptors.channels}, "
                             f"descriptors.image_size={cfg.descriptors.image_size}")
        return scorer
    if kind == "antipodal":
        c = cfg.candidates
        return AntipodalHeuristicScorer(GripperGeometry.load(cfg.gripper), c.friction_deg,
                                        c.antipodal_min_contacts, c.contact_thresh)
    raise InputError(f"scoring.kind: expected cnn or antipodal, got {kind!r}")


__all__ = ["Scorer", "load_scorer", "default_weights_path", "WEIGHTS_DIR"]
