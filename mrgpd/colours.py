"""The colours every picture shares: instances by id (the 2D overlay, the 3D view) and grasp scores
on one fixed scale, so that a score has the same colour in every view whatever the others are."""
from __future__ import annotations

import cv2
import numpy as np

# Grasp scores: (score, R, G, B) stops, interpolated between.
SCORE_STOPS = np.array([[0.0, 215, 40, 40], [0.5, 235, 200, 30], [1.0, 40, 170, 60]])
SCORE_SCALE_TEXT = "grasp colour = score: red 0, yellow 0.5, green 1"


def instance_rgb(i: int) -> tuple[int, int, int]:
    """A stable, distinct RGB colour per instance id (golden-angle hues)."""
    hsv = np.uint8([[[int(i * 137.508) % 180, 200, 255]]])
    return tuple(int(c) for c in cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0])


def score_rgb(scores: np.ndarray) -> np.ndarray:
    """(N,3) uint8 RGB of (N,) grasp scores on the fixed scale SCORE_STOPS (red 0, yellow 0.5,
    green 1; below 0 or NaN is red, above 1 green): a grasp's colour does not depend on the others."""
    s = np.nan_to_num(np.asarray(scores, dtype=np.float64).reshape(-1), nan=0.0)
    s = np.clip(s, 0.0, 1.0)
    return np.stack([np.interp(s, SCORE_STOPS[:, 0], SCORE_STOPS[:, k]) for k in (1, 2, 3)],
                    axis=1).round().astype(np.uint8)


__all__ = ["SCORE_STOPS", "SCORE_SCALE_TEXT", "instance_rgb", "score_rgb"]
