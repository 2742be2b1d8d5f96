"""ONNX files for the ONNX Runtime backend (`runtime.backend: onnx`): derived, cached, opened.

One format is shipped, the other derived. The package carries each network once, as the fp16
torch weights file in mrgpd/weights/ that training writes and the torch backend reads; the fp32
ONNX file that ONNX Runtime runs is made from it once, on first use, and kept in a cache folder.
Shipping the ONNX files too would grow the repository by a second copy of every network, twice
the size (fp32: 177 MB for the Mask R-CNN), rewritten with every retraining and free to drift
from the .pt it was made from; derived, it cannot. Neither running nor deriving needs torch:
the weights are read with numpy (mrgpd.pt_files) and put into the shipped graph template of
their network (mrgpd.onnx_templates, 0.5 MB); torch is needed only for weights of a structure
no template was cut for yet (a user's own classes), once.

The cache folder is `$MRGPD_CACHE`, else `$XDG_CACHE_HOME/mrgpd`, else `~/.cache/mrgpd`; the
files lie in its `onnx/` folder, named by the network, the sha256 of the weights file and a
digest of the exporter's version and the settings baked into the graph (`derived_path`): new
weights, a changed export or another threshold make a new file, never a stale hit.

Files are written atomically (mrgpd.io.atomic_write_bytes: a temporary file opened
O_EXCL|O_NOFOLLOW, then a rename; a symbolic link in the file's place is refused) and a cached
file is read only when it is a regular file, not a link, and ONNX Runtime is given its checked
path. Beside each cached Mask R-CNN file the cache keeps ONNX Runtime's optimised graph of it
(`optimised_path`), made on its first use, from which later sessions open.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Callable

import onnxruntime as ort

from .errors import InputError
from .io import atomic_write_bytes, atomic_write_text, check_file, confined_path, read_bytes_limited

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


#: the cache's record of the weights files it has hashed (`weights_sha256`)
DIGESTS_FILE = "weights-sha256.json"
MAX_DIGESTS = 256


def _stat_key(path: Path) -> str:
    """What identifies a file's content without reading it: device, inode, size, and the
    modification and status-change times in ns (any write moves the change time, which no
    call can set back)."""
    st = os.stat(path)
    return f"{st.st_dev}:{st.st_ino}:{st.st_size}:{st.st_mtime_ns}:{st.st_ctime_ns}"


def weights_sha256(path: str | Path) -> str:
    """`file_sha256` of a weights file, remembered in the cache folder by the file's `_stat_key`:
    a process that opens the same weights again skips reading and hashing them (88 MB for the
    Mask R-CNN: 0.18 s of a detect's start). A rewritten file has another key and is hashed anew;
    an unreadable or foreign record is ignored and rewritten."""
    path = Path(path)
    if not path.is_file():
        return file_sha256(path)   # the bounded reader's one-line error: missing, a FIFO, a device
    prefix = f"{path.resolve()}|"
    key, record = prefix + _stat_key(path), cache_dir() / DIGESTS_FILE
    try:
        known = json.loads(read_bytes_limited(record, 1 << 20, "digests")) if is_cached(record) else {}
    except (InputError, ValueError):
        known = {}
    known = known if isinstance(known, dict) else {}
    hit = known.get(key)
    if isinstance(hit, str) and len(hit) == 64:
        return hit
    digest = file_sha256(path)
    known = {k: v for k, v in known.items() if not k.startswith(prefix)}
    known[key] = digest
    try:
        record.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(record, json.dumps(dict(list(known.items())[-MAX_DIGESTS:]), indent=0))
    except (InputError, OSError):
        pass   # a cache folder we cannot write: hash each time
    return digest


def derived_path(network: str, weights: str | Path, export_version: int, settings: dict) -> Path:
    """Where the ONNX file of `network` ('maskrcnn', 'scorer') derived from `weights` lives:
    cache_dir() / '<network>-<weights sha256, 16>-<digest of version and settings, 12>.onnx'."""
    digest = hashlib.sha256(json.dumps({"version": int(export_version), "settings": settings},
                                       sort_keys=True).encode()).hexdigest()
    return cache_dir() / f"{network}-{weights_sha256(weights)[:16]}-{digest[:12]}.onnx"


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
                 structure_of: Callable[[dict], dict], cut_template: Callable[[], object]) -> Path:
    """The cached ONNX file of `network` for `weights` (derived_path), made first where it is not
    there yet: the weights file is read with numpy (mrgpd.pt_files), `structure_of(its dict)` says
    what the graph depends on (an InputError for a file not of this network, given here the
    weights' path), and the template
    of that structure (mrgpd.onnx_templates: shipped, else one cut into the cache's templates/
    folder before) is filled with its tensors. Only where there is no such template is torch
    needed: `cut_template()` exports and cuts one, kept in the cache for the next weights."""
    path = derived_path(network, weights, export_version, settings)
    if is_cached(path):
        return path
    from .onnx_templates import (fill_template, save_template, shipped_template,  # lazy: imports onnx, 1.0-1.4 s;
                                 template_key, template_name)                     # a cache hit needs none of it
    from .pt_files import float32_state, read_pt  # lazy: only a cache miss reads the weights
    try:
        (path.parent / "templates").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{path.parent}: cannot make the ONNX cache folder ({e.strerror}; set MRGPD_CACHE)") from None
    blob = read_pt(weights, f"{network} weights")
    try:
        structure = structure_of(blob)
    except InputError as e:
        raise InputError(f"{weights}: {e}") from None
    state = blob.get("state_dict")
    if not isinstance(state, dict):
        raise InputError(f"{weights}: not an mrgpd {network} weights file (no state_dict)")
    key = template_key(network, export_version, settings, structure)
    template = shipped_template(network, key)
    if template is None:
        template = path.parent / "templates" / template_name(network, key)
        if not is_cached(template):
            save_template(cut_template(), template)
    atomic_write_bytes(path, fill_template(template, float32_state(state), str(weights)))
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


def _session_options(threads: int, level: ort.GraphOptimizationLevel) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, int(threads))
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = level
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    # No arena and no memory-pattern plan: each run's buffers go back when it ends instead of
    # staying reserved for the next (a detect process 730 -> 570 MB; the runs no slower here).
    so.enable_cpu_mem_arena = False
    so.enable_mem_pattern = False
    so.log_severity_level = 3  # errors only: a run's failure is raised to the caller anyway
    return so


def _load(model: Path, so: ort.SessionOptions, where: str) -> ort.InferenceSession:
    try:
        return ort.InferenceSession(str(model), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # ORT raises its own classes for a corrupt or foreign file
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise InputError(f"{where}: not an ONNX model ONNX Runtime can run ({first})") from None


def optimised_path(model: Path) -> Path:
    """Where the cache keeps ONNX Runtime's own optimised graph of the cached file `model`:
    beside it, named by ORT's version (another version optimises anew)."""
    return model.with_name(f"{model.stem}.ort{ort.__version__}-extended.onnx")


def _optimised(model: Path, where: str) -> Path:
    """The cached file `model`'s graph after ORT's EXTENDED optimisations (fusions and constant
    folding, none tied to the CPU's instruction set, unlike the ALL level's layout pass), made
    once: a session on such a file needs no optimisation pass and opens 3-4x faster (the Mask
    R-CNN: 0.3 against 1.0-1.2 s). ORT writes the file itself, by name, so it writes into a
    fresh private folder of the cache (mkdtemp: nothing there to follow or replace), and the
    file is then renamed into place."""
    out = optimised_path(model)
    if is_cached(out):
        return model_path(out, cached=True)
    tmp = Path(tempfile.mkdtemp(prefix=".opt-", dir=model.parent))
    try:
        so = _session_options(1, ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED)
        so.optimized_model_filepath = str(tmp / "model.onnx")
        _load(model, so, where)
        os.replace(tmp / "model.onnx", out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def open_session(model: Path, threads: int, where: str, blocked_layout: bool,
                 cached: bool = False) -> ort.InferenceSession:
    """An ONNX Runtime CPU session of the ONNX file `model` (checked by `model_path`), `threads`
    intra-op threads (at least 1), no spinning: idle pool threads would busy-wait on cores that
    the other stages and other jobs need. `blocked_layout`: ORT's full optimisation level, whose
    layout pass keeps a blocked (NCHWc) copy of the convolutions' weights: the scorer's batches
    of small images run 1.4-2x faster with it (16 against 23-39 ms for 128, 2 threads), the Mask
    R-CNN no faster (0.23 s either way) and 100 MB bigger, so it goes without. Without it, a
    `cached` file (one of the cache's) is opened from its optimised graph (`_optimised`), made
    on first use. A file ONNX Runtime cannot load is a one-line InputError naming `where`."""
    if blocked_layout:
        return _load(model, _session_options(threads, ort.GraphOptimizationLevel.ORT_ENABLE_ALL), where)
    if cached:
        return _load(_optimised(model, where), _session_options(threads, ort.GraphOptimizationLevel.ORT_DISABLE_ALL),
                     where)
    return _load(model, _session_options(threads, ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED), where)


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


__all__ = ["cache_dir", "file_sha256", "weights_sha256", "derived_path", "derived_file", "model_path", "open_session",
           "model_metadata", "check_cpu_fp32", "METADATA_KEY"]
