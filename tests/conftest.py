import os
from pathlib import Path

import pytest

# As the CLI does (mrgpd.cli._quiet_openmp): passive OpenMP waits, set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def shared_root() -> Path:
    """The shared read-only data folder: $MRGPD_SHARED, else `shared/` beside the repository."""
    env = os.environ.get("MRGPD_SHARED")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared"


@pytest.fixture(scope="session")
def shared() -> Path:
    """The shared data folder; the test skips (saying where it looked) when it is absent."""
    root = shared_root()
    if not root.is_dir():
        pytest.skip(f"shared data not present at {root} (set MRGPD_SHARED)")
    return root


@pytest.fixture
def shared_file(shared):
    """shared_file('real/krylon.pcd') -> its path; skips when that file is absent."""
    def get(relative: str) -> Path:
        path = shared / relative
        if not path.exists():
            pytest.skip(f"{path} not present in the shared data")
        return path
    return get


@pytest.fixture(scope="session", autouse=True)
def private_onnx_cache(tmp_path_factory):
    """Every test derives its ONNX files into a cache of its session's own, never the user's:
    the small networks tests train would pile up there, and no test may pass on a file an earlier
    run left. Processes the tests start inherit it through the environment."""
    root = tmp_path_factory.mktemp("mrgpd_cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MRGPD_CACHE", str(root))
        yield root
