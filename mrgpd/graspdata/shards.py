"""Writing grasp-label data: shards of samples and the run's summary.json (docs/FORMATS.md,
"Grasp-label data"); mrgpd.scoring.dataset.load_shards reads them back."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..io import atomic_write_bytes, atomic_write_text, npz_bytes
from .generate import SceneSamples


class ShardWriter:
    """Collects `SceneSamples` and writes a shard every `shard_size` samples."""

    def __init__(self, out_dir: str | Path, shard_size: int = 4000) -> None:
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.shard_size = shard_size
        self._buf: list[SceneSamples] = []
        self._n = 0
        self.shards = len(sorted(self.dir.glob("shard_*.npz")))

    def add(self, s: SceneSamples) -> None:
        if len(s.labels):
            self._buf.append(s)
            self._n += len(s.labels)
        if self._n >= self.shard_size:
            self.flush()

    def flush(self) -> None:
        if not self._buf:
            return
        b = self._buf
        path = self.dir / f"shard_{self.shards:05d}.npz"
        atomic_write_bytes(path, npz_bytes(
            compressed=True, images=np.concatenate([s.images for s in b]), labels=np.concatenate([s.labels for s in b]),
            scene=np.concatenate([np.full(len(s.labels), s.index, np.int32) for s in b]),
            widths=np.concatenate([s.widths for s in b]).astype(np.float16),
            antipodal_left=np.concatenate([np.minimum(s.left, 255) for s in b]).astype(np.uint8),
            antipodal_right=np.concatenate([np.minimum(s.right, 255) for s in b]).astype(np.uint8),
            labels_true=np.concatenate([s.labels_true for s in b]),
            depth_scale=np.concatenate([np.full(len(s.labels), s.depth_scale, np.float32) for s in b])))
        self.shards += 1
        self._buf, self._n = [], 0


def write_summary(out_dir: str | Path, summary: dict) -> Path:
    return atomic_write_text(Path(out_dir) / "summary.json", json.dumps(summary, indent=2))
