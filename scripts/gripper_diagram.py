"""The gripper files drawn: each hand seen along its x axis (closing direction y across, approach z
up), its boxes as the sampler and simulator use them, its frames (grasp, TCP, flange, GPD's hand
base, graspnetAPI's) and its dimensions.

    python scripts/gripper_diagram.py out/gripper_frames.png [panda robotiq_2f85 ...]
"""
from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from mrgpd.gripper import GripperGeometry  # noqa: E402

FRAMES = {"grasp": "tab:red", "tcp": "tab:purple", "flange": "tab:blue", "gpd": "tab:green", "graspnet": "tab:orange"}


def draw(ax, g: GripperGeometry) -> None:
    mm = 1000.0
    centres, half = g.finger_boxes(g.max_width)
    boxes = [(centres[i], half[i]) for i in range(2)] + [g.palm_box()]
    for c, h in boxes:
        ax.add_patch(Rectangle(((c[1] - h[1]) * mm, (c[2] - h[2]) * mm), 2 * h[1] * mm, 2 * h[2] * mm,
                               facecolor="0.8", edgecolor="0.3"))
    flange_z = g.T_grasp_frame("flange")[2, 3]
    palm_back = -g.finger_depth / 2 - g.palm_depth
    if flange_z < palm_back:
        r = g.finger_thickness
        ax.add_patch(Rectangle((-r * mm, flange_z * mm), 2 * r * mm, (palm_back - flange_z) * mm,
                               facecolor="0.9", edgecolor="0.5", linestyle="--"))
    ax.add_patch(Rectangle((-g.max_width / 2 * mm, -g.finger_depth / 2 * mm), g.max_width * mm, g.finger_depth * mm,
                           facecolor="none", edgecolor="tab:red", linestyle=":"))
    L = 12.0
    for k, (name, colour) in enumerate(FRAMES.items()):
        T = g.T_grasp_frame(name)
        o = T[:3, 3] * mm + np.array([0, (k - 2) * 1.5, 0])  # frames that coincide drawn side by side
        for axis, style in ((1, "-"), (2, "-")):
            d = T[:3, axis]
            ax.annotate("", xy=(o[1] + L * d[1], o[2] + L * d[2]), xytext=(o[1], o[2]),
                        arrowprops=dict(arrowstyle="->", color=colour, lw=1.5, linestyle=style))
        ax.plot(o[1], o[2], "o", color=colour, ms=4, label=f"{name}: z {T[2, 3] * mm:+.1f} mm")
    y0 = (g.max_width / 2 + g.finger_thickness) * mm
    ax.annotate("", xy=(-g.max_width / 2 * mm, g.finger_depth / 2 * mm + 6),
                xytext=(g.max_width / 2 * mm, g.finger_depth / 2 * mm + 6), arrowprops=dict(arrowstyle="<->"))
    ax.text(0, g.finger_depth / 2 * mm + 8, f"max_width {g.max_width * mm:.0f}", ha="center", fontsize=8)
    ax.annotate("", xy=(y0 + 4, -g.finger_depth / 2 * mm), xytext=(y0 + 4, g.finger_depth / 2 * mm),
                arrowprops=dict(arrowstyle="<->"))
    ax.text(y0 + 6, 0, f"finger_depth {g.finger_depth * mm:.0f}", fontsize=8, va="center")
    ax.text(y0 + 6, (palm_back + g.palm_depth / 2) * mm, f"palm_depth {g.palm_depth * mm:.0f}", fontsize=8,
            va="center")
    ax.set_title(f"{g.name}: finger {g.finger_thickness * mm:.0f} thick, {g.hand_height * mm:.0f} high (x)",
                 fontsize=9)
    ax.set_xlabel("y, closing (mm)")
    ax.set_ylabel("z, approach (mm)")
    ax.set_aspect("equal")
    ax.autoscale_view()
    lo = min(flange_z, palm_back) * mm - 10
    ax.set_ylim(lo, g.finger_depth / 2 * mm + 20)
    ax.set_xlim(-y0 - 10, y0 + 45)
    ax.legend(fontsize=7, loc="lower right")


def main(argv: list[str]) -> int:
    out = Path(argv[0]) if argv else Path("out/gripper_frames.png")
    names = argv[1:] or ["panda", "robotiq_2f85", "robotiq_2f140", "generic"]
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 6.0))
    for ax, name in zip(np.atleast_1d(axes), names):
        draw(ax, GripperGeometry.load(name))
    fig.suptitle("Gripper files: boxes, closing region (dotted), frames (y and z axes drawn), in mm", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
