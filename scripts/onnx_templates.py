#!/usr/bin/env python
"""Write the ONNX graph templates of the shipped weights into mrgpd/weights/templates/.

    .venv/bin/python scripts/onnx_templates.py

One template per shipped weights file's structure (mrgpd.onnx_templates): the Mask R-CNN with
the default segmentation settings, and each shipped scorer. Needs torch (the templates are cut
from torch's export). Run it when a network's export changes (its EXPORT_VERSION is raised) or
new weights change a structure; templates no shipped weights use any more are removed.
tests/test_onnx_templates.py fails while a shipped weights file has no template.
"""
from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> int:
    from mrgpd.config import SegmentationConfig
    from mrgpd.onnx_templates import SHIPPED_TEMPLATES, save_template, template_key, template_name
    from mrgpd.pt_files import read_pt
    from mrgpd.scoring import WEIGHTS_DIR, cnn_export, cnn_onnx
    from mrgpd.segmentation import SHIPPED_WEIGHTS, maskrcnn_export, maskrcnn_onnx

    seg = SegmentationConfig()
    jobs = [(maskrcnn_onnx.NETWORK, SHIPPED_WEIGHTS, maskrcnn_onnx.EXPORT_VERSION, maskrcnn_onnx.baked_settings(seg),
             maskrcnn_onnx.weights_structure, lambda w: maskrcnn_export.cut_template(w, seg))]
    jobs += [(cnn_onnx.NETWORK, w, cnn_onnx.EXPORT_VERSION, {}, cnn_onnx.weights_structure, cnn_export.cut_template)
             for w in sorted(WEIGHTS_DIR.glob("scorer_*.pt"))]
    written = set()
    for network, weights, version, settings, structure_of, cut in jobs:
        key = template_key(network, version, settings, structure_of(read_pt(weights, f"{network} weights")))
        path = save_template(cut(weights), SHIPPED_TEMPLATES / template_name(network, key))
        written.add(path.name)
        print(f"{weights.name}: {path.relative_to(REPO)} ({path.stat().st_size / 1e6:.2f} MB)")
    for old in SHIPPED_TEMPLATES.glob("*.template.onnx"):
        if old.name not in written:
            old.unlink()
            print(f"removed {old.relative_to(REPO)}: no shipped weights use it")
    return 0


if __name__ == "__main__":
    sys.exit(main())
