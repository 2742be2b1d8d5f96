"""What the two networks share: device choice, bf16 autocast, fp16 weights files on disk."""
from __future__ import annotations

import contextlib
import io
from pathlib import Path

import torch

from .errors import InputError
from .io import atomic_write_bytes, read_bytes_limited
from .pt_files import MAX_TORCH_FILE_BYTES


def pick_device(device: str) -> torch.device:
    """runtime.device: 'auto' = CUDA when present, else CPU; 'cpu'; 'cuda' (an error without one)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device not in ("cpu", "cuda"):
        raise InputError(f"runtime.device: expected auto, cpu or cuda, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("runtime.device: cuda asked for but no CUDA device is available")
    return torch.device(device)


def resolve_precision(precision: str, device: torch.device) -> str:
    """runtime.precision -> 'bf16' or 'fp32'. 'auto' is bf16 only where the hardware runs it
    natively (CUDA with bf16; a CPU whose oneDNN has bf16 kernels: AVX512-BF16 or AMX). On other
    CPUs (AVX2 only) bf16 autocast is emulated and about 25x slower than fp32 (the shipped Mask
    R-CNN: 233 s against 4.3 s per 640x480 view on a 2-core AVX2 EPYC), so 'auto' is fp32 there."""
    if precision == "auto":
        if device.type == "cuda":
            return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
        try:
            native = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):  # a torch build without oneDNN
            native = False
        return "bf16" if native else "fp32"
    if precision not in ("bf16", "fp32"):
        raise InputError(f"runtime.precision: expected auto, bf16 or fp32, got {precision!r}")
    return precision


@contextlib.contextmanager
def torch_threads(threads: int):
    """torch's intra-op threads set to `threads` (at least 1) inside the block and put back after:
    runtime.threads for one pipeline run, without changing the process for anyone else."""
    before = torch.get_num_threads()
    threads = max(1, int(threads))
    if threads != before:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def autocast(device: torch.device, precision: str):
    """runtime.precision: 'bf16' = bf16 autocast (CPU or CUDA), 'fp32' = none, 'auto' = bf16 where
    the hardware has it (resolve_precision)."""
    precision = resolve_precision(precision, device)
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def fp16_state(state_dict: dict) -> dict:
    """A state dict with floating tensors in fp16, on the CPU (the shipped format)."""
    return {k: (v.detach().cpu().half() if v.is_floating_point() else v.detach().cpu())
            for k, v in state_dict.items()}


def fp32_state(state_dict: dict) -> dict:
    """A state dict with floating tensors back in fp32."""
    return {k: (v.float() if v.is_floating_point() else v) for k, v in state_dict.items()}


def distinct_state(state_dict: dict, seed: int = 0, relative: float = 1e-3) -> dict:
    """A float32 copy of a state dict with each floating value scaled by 1 + `relative` * N(0,1)
    noise and each zero replaced by `relative` * N(0,1) (seeded): no two tensors share their
    values any more (a fresh network's norms are all ones, its biases all zeros), while every
    non-zero value keeps its sign, so variances stay positive. What ONNX templates are cut from
    (mrgpd.onnx_templates.make_template), so that each initializer names one tensor."""
    g = torch.Generator().manual_seed(int(seed))
    out = {}
    for k, v in state_dict.items():
        v = v.detach().cpu()
        if v.is_floating_point():
            v = v.float()
            v = torch.where(v == 0, relative * torch.randn(v.shape, generator=g),
                            v * (1.0 + relative * torch.randn(v.shape, generator=g)))
        out[k] = v
    return out


def numpy_state(state_dict: dict) -> dict:
    """A state dict's tensors as numpy arrays (floating ones in float32), as mrgpd.pt_files reads them."""
    return {k: (v.detach().cpu().float().numpy() if v.is_floating_point() else v.detach().cpu().numpy())
            for k, v in state_dict.items()}


def save_atomic(obj, path: str | Path) -> Path:
    """torch.save into memory, then `mrgpd.io.atomic_write_bytes`: a crash never leaves half a
    file, and a symbolic link, device or FIFO at `path` is refused, not written through."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_file(path: str | Path, fmt: str | tuple[str, ...], what: str, hint: str) -> dict:
    """Load a torch file (weights_only) whose 'format' field is `fmt`; errors name the file.

    what: e.g. 'scorer weights'; hint: how to make the file, e.g. 'train them with `mrgpd train-scorer`'.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: {what} not found ({hint})")
    # Through the bounded reader: a FIFO or a link to /dev/zero is refused, not read forever.
    data = read_bytes_limited(path, MAX_TORCH_FILE_BYTES, what)
    try:
        blob = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated or foreign file
        raise InputError(f"{path}: not a {what} file (unreadable: {type(e).__name__})") from None
    formats = (fmt,) if isinstance(fmt, str) else fmt
    if not isinstance(blob, dict) or blob.get("format") not in formats:
        raise InputError(f"{path}: not an mrgpd {what} file (format is not {' or '.join(formats)})")
    return blob
