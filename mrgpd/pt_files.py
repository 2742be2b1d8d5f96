"""torch weights files (`.pt`, torch.save's zip format) read with numpy alone: no torch, no code run.

What the ONNX files are derived from (mrgpd.onnx_templates) without torch installed. A .pt file
is a zip archive of one pickle (`<name>/data.pkl`) and the raw bytes of each tensor's storage
(`<name>/data/<key>`, little-endian). The pickle is read by an Unpickler that knows only what
our weights files hold: dicts, lists, tuples, numbers, strings, `collections.OrderedDict`,
torch's typed storages (as markers of their dtype) and `torch._utils._rebuild_tensor_v2`, each
tensor rebuilt as a numpy array. Any other global is refused, so a file can name no function
to run (pickle's danger): it is a one-line InputError, as is a truncated or foreign file.
"""
from __future__ import annotations

import collections
import io
import pickle
import zipfile
from pathlib import Path

import numpy as np

from .errors import InputError
from .io import read_bytes_limited

#: the largest weights file read (the Mask R-CNN's training checkpoint is about 0.5 GB)
MAX_TORCH_FILE_BYTES = 4 * 1024 ** 3

#: torch's typed storages -> numpy dtypes (little-endian, as torch.save writes them)
_STORAGE_DTYPES = {
    "HalfStorage": "<f2", "FloatStorage": "<f4", "DoubleStorage": "<f8", "BFloat16Storage": None,
    "LongStorage": "<i8", "IntStorage": "<i4", "ShortStorage": "<i2", "CharStorage": "i1",
    "ByteStorage": "u1", "BoolStorage": "?",
}


class _StorageType:
    """A typed storage class named in the pickle: only its dtype matters here."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.dtype = _STORAGE_DTYPES[name]


def _rebuild_tensor(storage: np.ndarray, offset: int, size, stride, *_rest) -> np.ndarray:
    """torch._utils._rebuild_tensor_v2's arguments -> a numpy array (a copy, C-contiguous)."""
    size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
    if len(size) != len(stride) or any(s < 0 for s in size) or int(offset) < 0:
        raise ValueError("a tensor with a malformed size or stride")
    if 0 in size:
        return np.zeros(size, storage.dtype)
    last = int(offset) + sum((n - 1) * s for n, s in zip(size, stride))
    if last >= len(storage) or any(s < 0 for s in stride):
        raise ValueError("a tensor reaching past its storage")
    if int(np.prod(size, dtype=object)) > len(storage):
        # a broadcast (stride 0) tensor: weights never are one, and its copy could be any size
        raise ValueError("a tensor with more values than its storage")
    view = np.lib.stride_tricks.as_strided(storage[int(offset):], size, [s * storage.itemsize for s in stride],
                                           writeable=False)
    return np.array(view, order="C")  # a copy; unlike ascontiguousarray, a 0-d tensor stays 0-d


class _WeightsUnpickler(pickle.Unpickler):
    def __init__(self, data: bytes, archive: zipfile.ZipFile, root: str) -> None:
        super().__init__(io.BytesIO(data))
        self.archive, self.root = archive, root
        self.storages: dict[str, np.ndarray] = {}

    def find_class(self, module: str, name: str):
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild_tensor
        if module == "torch" and name in _STORAGE_DTYPES and _STORAGE_DTYPES[name] is not None:
            return _StorageType(name)
        raise pickle.UnpicklingError(f"it names {module}.{name}, which a weights file never holds")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType) and isinstance(pid[2], str)):
            raise pickle.UnpicklingError("a storage reference of an unknown kind")
        kind, key = pid[1], pid[2]
        if key not in self.storages:
            raw = self.archive.read(f"{self.root}/data/{key}")
            self.storages[key] = np.frombuffer(raw, dtype=np.dtype(kind.dtype))
        return self.storages[key]


def read_pt(path: str | Path, what: str) -> dict:
    """The dict a torch weights file holds, its tensors as numpy arrays (their dtypes: fp16 stays
    fp16). `what` names the file in errors (e.g. 'scorer weights'). A missing, foreign, truncated
    or over-large file, or one whose pickle names anything but tensors and containers, is a
    one-line InputError."""
    path = Path(path)
    data = read_bytes_limited(path, MAX_TORCH_FILE_BYTES, what)
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        names = archive.namelist()
        pickles = [n for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
        if len(pickles) != 1:
            raise ValueError("no single data.pkl")
        if sum(i.file_size for i in archive.infolist()) > MAX_TORCH_FILE_BYTES:
            raise ValueError("entries larger than the file limit")  # a zip bomb, not weights
        root = pickles[0].split("/")[0]
        blob = _WeightsUnpickler(archive.read(pickles[0]), archive, root).load()
    except (pickle.UnpicklingError, zipfile.BadZipFile, ValueError, KeyError, EOFError, TypeError,
            AttributeError, IndexError, OverflowError, MemoryError, RecursionError) as e:
        raise InputError(f"{path}: not a {what} file we can read ({type(e).__name__}: {str(e)[:120]})") from None
    if not isinstance(blob, dict):
        raise InputError(f"{path}: not a {what} file (it holds a {type(blob).__name__}, not a dict)")
    return blob


def float32_state(state: dict) -> dict[str, np.ndarray]:
    """A state dict's floating arrays in float32 (as torch_utils.fp32_state), the rest as they are."""
    return {k: (v.astype(np.float32) if isinstance(v, np.ndarray) and v.dtype.kind == "f" else v)
            for k, v in state.items()}


__all__ = ["read_pt", "float32_state", "MAX_TORCH_FILE_BYTES"]
