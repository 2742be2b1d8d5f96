"""PyBullet's own prints kept off the terminal: its C code writes "argv[0]=" to fd 1 at every
connect and "pybullet build time: ..." to fd 2 when it loads, which broke into the progress
bar once per round (and once per worker). Everything else it writes passes through.

The filter swaps the file descriptor itself (os.dup2), since these lines come from C
`printf`, not from Python's sys.stdout; the C buffer is flushed before the swap back, so
nothing is left to appear later. While a filter is on, other threads' writes to that fd are
held and written after it (unfiltered lines pass through unchanged).
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import tempfile

from pybullet_utils.bullet_client import BulletClient

_DROP = (b"argv[0]=", b"pybullet build time:")


def _flush_c_stdio() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # no C library to call (e.g. Windows): nothing buffered there
        pass


@contextlib.contextmanager
def pybullet_lines_dropped(fd: int):
    """Run the body with `fd` (1 or 2) captured, then write back what it wrote less PyBullet's lines."""
    stream = sys.stdout if fd == 1 else sys.stderr
    try:
        stream.flush()
        saved = os.dup(fd)
    except (OSError, ValueError, AttributeError):  # fd closed, or a stream without a file: nothing to filter
        yield
        return
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), fd)
        try:
            yield
        finally:
            _flush_c_stdio()
            with contextlib.suppress(OSError, ValueError, AttributeError):
                stream.flush()
            os.dup2(saved, fd)
            os.close(saved)
            capture.seek(0)
            kept = b"".join(line for line in capture.read().splitlines(keepends=True) if not line.startswith(_DROP))
            if kept:
                os.write(fd, kept)


with pybullet_lines_dropped(2):
    import pybullet  # noqa: E402 (loaded here first, with its build-time banner filtered)


def connect_direct():
    """A `BulletClient` in DIRECT mode, its connect line filtered from fd 1."""
    with pybullet_lines_dropped(1):
        return BulletClient(connection_mode=pybullet.DIRECT)
