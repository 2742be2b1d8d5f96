"""The scorer's training data: reading the grasp-label shards that `mrgpd gen-grasp-data`
(mrgpd.graspdata) writes.

Shards: `shard_XXXXX.npz` with images (n,C,S,S) uint8, labels (n,) uint8 (the
training label: true geometry registered to the view's global depth scale),
labels_true (n,) uint8 (true geometry as placed), scene (n,) int32, widths (n,)
float16, antipodal_left/right (n,) uint8, depth_scale (n,) float32 (docs/FORMATS.md).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import TRAINING_LABELS
from ..errors import InputError




def load_shards(data_dir: str | Path, label: str = "registered") -> dict[str, np.ndarray]:
    """All shards of a data folder concatenated: images (N,C,S,S) uint8, labels (N,), scene (N,).

    label: 'registered' (the shards' `labels`: true geometry registered to the view's depth scale)
    or 'as_placed' (`labels_true`: true geometry where it is, what execution meets).
    """
    if label not in TRAINING_LABELS:
        raise InputError(f"train_scorer.label: expected one of {', '.join(TRAINING_LABELS)}, got {label!r}")
    key = "labels" if label == "registered" else "labels_true"
    d = Path(data_dir)
    if not d.is_dir():
        raise InputError(f"{d}: data folder not found (make it with `mrgpd gen-grasp-data`)")
    files = sorted(d.glob("shard_*.npz"))
    files = [f for f in files if not f.name.endswith(".tmp.npz")]
    if not files:
        raise InputError(f"{d}: no shard_*.npz files (make them with `mrgpd gen-grasp-data`)")
    parts: dict[str, list] = {"images": [], "labels": [], "scene": []}
    for f in files:
        try:
            with np.load(f, allow_pickle=False) as z:  # data only: no pickled objects
                parts["images"].append(z["images"])
                parts["scene"].append(z["scene"])
                parts["labels"].append(z[key])
        except (OSError, KeyError, ValueError) as e:
            raise InputError(f"{f}: not a grasp-data shard with '{key}' ({e})") from None
    return {k: np.concatenate(v) for k, v in parts.items()}
