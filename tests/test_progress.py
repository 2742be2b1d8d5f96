"""Progress bars quiet off a terminal, and PyBullet's connect line kept off stdout."""
from __future__ import annotations

import ctypes
import io

import pybullet
from pybullet_utils.bullet_client import BulletClient

from mrgpd.progress import progress_bar
from mrgpd.sim.bullet_output import connect_direct


def _fd1_after(fn, capfd) -> str:
    capfd.readouterr()
    client = fn()
    ctypes.CDLL(None).fflush(None)  # C stdio buffers fd 1 when it is not a terminal: flush before reading
    client.disconnect()
    return capfd.readouterr().out


def test_connect_prints_nothing_to_fd1(capfd):
    # The control: PyBullet's own connect writes its line (so this test can see it).
    assert "argv[0]=" in _fd1_after(lambda: BulletClient(connection_mode=pybullet.DIRECT), capfd)
    assert _fd1_after(connect_direct, capfd) == ""


def test_other_output_passes_through(capfd):
    import os

    from mrgpd.sim.bullet_output import pybullet_lines_dropped

    capfd.readouterr()
    with pybullet_lines_dropped(1):
        os.write(1, b"argv[0]=\nkept line\n")
    assert capfd.readouterr().out == "kept line\n"


class _Stream(io.StringIO):
    def __init__(self, tty: bool):
        super().__init__()
        self._tty = tty

    def isatty(self) -> bool:
        return self._tty


def test_progress_bar_quiet_off_a_terminal():
    off = _Stream(tty=False)
    with progress_bar(10, "rounds", "round", file=off) as bar:
        bar.update(10)
    assert off.getvalue() == ""
    on = _Stream(tty=True)
    with progress_bar(10, "rounds", "round", file=on) as bar:
        for _ in range(10):
            bar.update(1)
    text = on.getvalue()
    assert "rounds" in text and "10/10" in text and "round/s" in text  # count, rate (and ETA while running)
