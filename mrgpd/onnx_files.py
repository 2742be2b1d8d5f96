"""ONNX files for the ONNX Runtime backend (`runtime.backend: onnx`): derived, cached, opened.

One format is shipped, the other derived. The package carries each network once, as the fp16
torch weights file in mrgpd/weights/ that training writes and the torch backend reads; the fp32
ONNX file that ONNX Runtime runs is made from it with torch, once, on first use, and kept in a
cache folder. Shipping the ONNX files too would grow the repository by a second copy of every
network, twice the size (fp32: 177 MB for the Mask R-CNN), rewritten with every retraining and
free to drift from the .pt it was made from; derived, it cannot. Running needs no torch; deriving
does, once per weights file (a machine without torch is given the cache folder, or the files).

The cache folder is `$MRGPD_CACHE`, else `$XDG_CACHE_HOME/mrgpd`, else `~/.cache/mrgpd`; the
files lie in its `onnx/` folder, named by the network, the sha256 of the weights file and a
digest of the exporter's version and the settings baked into the graph (`derived_path`): new
weights, a changed export or another threshold make a new file, never a stale hit.

Files are written atomically (mrgpd.io.atomic_write_bytes: a temporary file opened
O_EXCL|O_NOFOLLOW, then a rename; a symbolic link in the file's place is refused) and a cached
file is read only when it is a regular file, not a link; ONNX Runtime is given its bytes, never
the path.
"""
from __future__ import annotations

import hashlib
import json
import os
import stat
from pathlib import Path
from typing import Callable

import onnxruntime as ort

from .errors import InputError
from .io import check_file, confined_path, read_bytes_limited

#: the custom metadata key of our ONNX files: a JSON object (network, version, settings, ...)
METADATA_KEY = "mrgpd"
#: protobuf's limit on one serialised model (larger needs external data files, which we never write)
MAX_ONNX_BYTES = 2 ** 31 - 1


def cache_dir() -> Path:
    """The folder derived ONNX files are kept in (see the module docstring)."""
    root = os.environ.get("MRGPD_CACHE")
    if not root:
        xdg = os.environ.get("XDG_CACHE_HOME")
        root = Path(xdg) / "mrgpd" if xdg else Path.home() / ".cache" / "mrgpd"
    return Path(root) / "onnx"


def file_sha256(path: str | Path) -> str:
    """The hex sha256 of a file's bytes, read through the bounded reader (a missing file, a FIFO
    or a device: a one-line InputError)."""
    return hashlib.sha256(read_bytes_limited(path, MAX_ONNX_BYTES, "weights")).hexdigest()


def derived_path(network: str, weights: str | Path, export_version: int, settings: dict) -> Path:
    """Where the ONNX file of `network` ('maskrcnn', 'scorer') derived from `weights` lives:
    cache_dir() / '<network>-<weights sha256, 16>-<digest of version and settings, 12>.onnx'."""
    digest = hashlib.sha256(json.dumps({"version": int(export_version), "settings": settings},
                                       sort_keys=True).encode()).hexdigest()
    return cache_dir() / f"{network}-{file_sha256(weights)[:16]}-{digest[:12]}.onnx"


def is_cached(path: Path) -> bool:
    """True when a regular file (not a link) is at `path`; a link or anything else there is a
    one-line InputError: the cache holds only files we wrote."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return False
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{path}: a cached ONNX file that is not a regular file (a link?); remove it")
    return True


def derived_file(network: str, weights: str | Path, export_version: int, settings: dict,
                 export: Callable[[Path], object]) -> Path:
    """The cached ONNX file of `network` for `weights` (derived_path), made first by
    `export(path)` (which writes it atomically) when it is not there yet."""
    path = derived_path(network, weights, export_version, settings)
    if not is_cached(path):
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            problem = f"{path.parent}: cannot make the ONNX cache folder ({e.strerror}; set MRGPD_CACHE)"
            raise InputError(problem) from None
        export(path)
    return path


def model_path(path: str | Path, cached: bool) -> Path:
    """An ONNX file checked for ONNX Runtime to read by name: a regular file under the size limit
    (no FIFO, no device); a cached one, besides, not a link and inside the cache folder. ONNX
    Runtime is given the path, not our copy of the bytes: reading the bytes first held the model
    twice at load (a detect process 170 MB higher)."""
    path = Path(path)
    if cached:
        if not is_cached(path):
            raise InputError(f"{path}: the cached ONNX file is gone")
        path = confined_path(path, path.parent, "ONNX file")
    check_file(path, "ONNX file", MAX_ONNX_BYTES)
    return path


def open_session(model: Path, threads: int, where: str, blocked_layout: bool) -> ort.InferenceSession:
    """An ONNX Runtime CPU session of the ONNX file `model` (checked by `model_path`), `threads`
    intra-op threads (at least 1), no spinning: idle pool threads would busy-wait on cores that
    the other stages and other jobs need. `blocked_layout`: ORT's full optimisation level, whose
    layout pass keeps a blocked (NCHWc) copy of the convolutions' weights: the scorer's batches
    of small images run 1.4-2x faster with it (16 against 23-39 ms for 128, 2 threads), the Mask
    R-CNN no faster (0.23 s either way) and 100 MB bigger, so it goes without. A file ONNX
    Runtime cannot load is a one-line InputError naming `where`."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, int(threads))
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if blocked_layout
                                   else ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED)
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3  # errors only: a run's failure is raised to the caller anyway
    try:
        return ort.InferenceSession(str(model), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # ORT raises its own classes for a corrupt or foreign file
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise InputError(f"{where}: not an ONNX model ONNX Runtime can run ({first})") from None


def model_metadata(session: ort.InferenceSession, network: str, where: str) -> dict:
    """Our metadata (METADATA_KEY) of a session's model, checked to be of `network`; an
    InputError naming `where` for an ONNX file we did not export."""
    raw = session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
    try:
        meta = json.loads(raw) if raw else None
    except ValueError:
        meta = None
    if not isinstance(meta, dict) or meta.get("network") != network:
        raise InputError(f"{where}: not an mrgpd {network} ONNX file (no '{METADATA_KEY}' metadata of that network)")
    return meta


def check_cpu_fp32(precision: str, device: str) -> None:
    """The ONNX Runtime backend runs fp32 on the CPU: runtime.precision auto or fp32, runtime.device
    auto or cpu; anything else is a one-line InputError."""
    if precision not in ("auto", "fp32"):
        raise InputError(f"runtime.precision: the onnx backend runs fp32 (got {precision!r}; use auto or fp32, "
                         "or runtime.backend=torch)")
    if device not in ("auto", "cpu"):
        raise InputError(f"runtime.device: the onnx backend runs on the CPU (got {device!r}; use auto or cpu, "
                         "or runtime.backend=torch)")


__all__ = ["cache_dir", "file_sha256", "derived_path", "derived_file", "model_path", "open_session",
           "model_metadata", "check_cpu_fp32", "METADATA_KEY"]
