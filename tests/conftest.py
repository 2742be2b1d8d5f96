import os

# As the CLI does (mrgpd.cli._quiet_openmp): passive OpenMP waits, set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


import pathlib

import pytest


@pytest.fixture
def shared_dir():
    """The shared read-only data folder (research-licensed real frames, GPD's bench clouds):
    $MRGPD_SHARED, else ../shared beside the repository; the test skips when it is absent."""
    path = pathlib.Path(os.environ.get("MRGPD_SHARED", pathlib.Path(__file__).resolve().parents[1].parent / "shared"))
    if not path.is_dir():
        pytest.skip(f"shared data not present ({path}; set MRGPD_SHARED)")
    return path
