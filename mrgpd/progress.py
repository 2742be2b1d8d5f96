"""Progress bars of the long commands (rounds, scenes, training steps): count, rate and ETA on
stderr when it is a terminal, nothing otherwise (logs and pipes stay clean)."""
from __future__ import annotations

import sys

from tqdm import tqdm


def progress_bar(total: int | None, desc: str, unit: str, initial: int = 0, file=None, enabled: bool = True):
    """A tqdm bar over `total` units on `file` (default stderr); shown only when `enabled` and `file`
    is a terminal (a disabled bar takes updates and prints nothing)."""
    file = sys.stderr if file is None else file
    try:
        on_terminal = bool(file.isatty())
    except (AttributeError, ValueError):
        on_terminal = False
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, file=file, disable=not (enabled and on_terminal),
                dynamic_ncols=True, smoothing=0.1)
