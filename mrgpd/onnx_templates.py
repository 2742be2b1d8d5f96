"""ONNX files made from a weights file without torch: the traced graph, filled with the weights.

An exported ONNX file is a graph plus the network's weights. The graph depends on the network's
structure (its architecture, class names or image size), on the settings baked into it and on
the export's version, not on the weights' values. So the package ships, for the structure of
each shipped weights file, the graph with its weights left out (a template: 0.48 MB for the
Mask R-CNN, whose full file is 177 MB), and the ONNX file ONNX Runtime runs is made by putting
the weights file's tensors (read with numpy alone, mrgpd.pt_files) into it. Filled with the
weights it was exported from, a template gives the exporter's file byte for byte.

A template records, for each of its weight initializers, the tensor of the weights file it is
made of and how (`TRANSFORMS`): `copy` (reshaped), `standardise` (weight standardisation folded
into the convolution, as maskrcnn_export.fold_weight_standardisation) or `conv_bn_weight` /
`conv_bn_bias` (a BatchNorm folded into the convolution before it, as cnn.fused_for_inference).
It is cut (`make_template`) from an exported file and the state dict it was exported from, by
matching every floating initializer to exactly one transform of one tensor (or set of tensors):
one that matches none or several is an error, never a constant left in the template, where it
would hold the values of the weights it was cut from.

Templates are named by `template_key`: shipped in mrgpd/weights/templates/ (for the shipped
weights, written by scripts/onnx_templates.py), else cut into the cache's templates/ folder
(mrgpd.onnx_files.derived_file; with torch, once, for weights of another structure). They are
cut from the weights made distinct (torch_utils.distinct_state), since a fresh network's norms
all hold ones and an initializer must name one tensor.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
from onnx import numpy_helper

from .errors import InputError
from .io import atomic_write_bytes, check_file

#: the shipped templates
SHIPPED_TEMPLATES = Path(__file__).resolve().parent / "weights" / "templates"
#: the metadata key of a template's weight map (removed from the files filled from it)
TEMPLATE_KEY = "mrgpd_template"
MAX_TEMPLATE_BYTES = 64 * 1024 ** 2
TRANSFORMS = ("copy", "standardise", "conv_bn_weight", "conv_bn_bias")
#: eps of WSConv2d and of BatchNorm2d (both torch's defaults): fixed by the networks' code
STANDARDISE_EPS = 1e-5
BN_EPS = 1e-5


def template_key(network: str, export_version: int, settings: dict, structure: dict) -> str:
    """What a template is valid for, as 16 hex digits: the network, the export's version, the
    baked settings and the weights file's structure (all but the tensors' values)."""
    doc = {"network": network, "version": int(export_version), "settings": settings, "structure": structure}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def template_name(network: str, key: str) -> str:
    return f"{network}-{key}.template.onnx"


def shipped_template(network: str, key: str) -> Path | None:
    """The shipped template of `network` for `key`, or None."""
    path = SHIPPED_TEMPLATES / template_name(network, key)
    return path if path.is_file() else None


def _standardise(w: np.ndarray) -> np.ndarray:
    w = w.astype(np.float32)
    axes = tuple(range(1, w.ndim))
    mean, var = w.mean(axis=axes, keepdims=True), w.var(axis=axes, keepdims=True)
    return ((w - mean) * (np.float32(1.0) / np.sqrt(var + np.float32(STANDARDISE_EPS)))).astype(np.float32)


# The BatchNorm fold in torch's order of operations (torch.nn.utils.fusion.fuse_conv_bn_weights),
# so that the float32 results are torch's to the bit.
def _rsqrt_var(state: dict, bn: str) -> np.ndarray:
    return np.float32(1.0) / np.sqrt(state[f"{bn}.running_var"] + np.float32(BN_EPS))


def _conv_bn_weight(state: dict, conv: str, bn: str) -> np.ndarray:
    w = state[f"{conv}.weight"]
    scale = state[f"{bn}.weight"] * _rsqrt_var(state, bn)
    return (w * scale.reshape((-1,) + (1,) * (w.ndim - 1))).astype(np.float32)


def _conv_bn_bias(state: dict, conv: str, bn: str) -> np.ndarray:
    b = state.get(f"{conv}.bias")
    b = np.zeros_like(state[f"{bn}.running_mean"]) if b is None else b
    return ((b - state[f"{bn}.running_mean"]) * _rsqrt_var(state, bn) * state[f"{bn}.weight"]
            + state[f"{bn}.bias"]).astype(np.float32)


def _apply(rule: dict, state: dict) -> np.ndarray:
    how = rule["how"]
    if how == "copy":
        return state[rule["key"]]
    if how == "standardise":
        return _standardise(state[rule["key"]])
    if how == "conv_bn_weight":
        return _conv_bn_weight(state, rule["conv"], rule["bn"])
    if how == "conv_bn_bias":
        return _conv_bn_bias(state, rule["conv"], rule["bn"])
    raise ValueError(f"unknown transform {how!r}")


def _close(x: np.ndarray, a: np.ndarray) -> bool:
    """The same values to float32 rounding (relative to the tensor's largest): distinct weights
    (torch_utils.distinct_state) differ by 1e-3 of each value."""
    if x.size != a.size:
        return False
    scale = float(np.abs(a).max()) if a.size else 0.0
    return bool(np.max(np.abs(x.ravel() - a.ravel()), initial=0.0) <= 1e-5 * scale)


def _candidates(state: dict[str, np.ndarray]) -> dict[int, list]:
    """Every (rule, make) a floating initializer may be made of, by the size of its value: each
    float32 tensor copied, each 4-d one standardised, each conv with each BatchNorm of its width
    folded (`make()` computes the value with `_apply`, only when asked)."""
    floats = {k: v for k, v in state.items() if isinstance(v, np.ndarray) and v.dtype == np.float32}
    bns = [k[:-len(".running_var")] for k in floats if k.endswith(".running_var")]
    bns = [b for b in bns if all(f"{b}.{p}" in floats for p in ("weight", "bias", "running_mean"))]
    rules: list[tuple[int, dict]] = []   # (size of the value, rule)
    for k, v in floats.items():
        rules.append((v.size, {"how": "copy", "key": k}))
        if v.ndim != 4:
            continue
        rules.append((v.size, {"how": "standardise", "key": k}))
        if not k.endswith(".weight"):
            continue
        for bn in bns:
            if floats[f"{bn}.running_var"].shape[0] == v.shape[0]:
                r = {"conv": k[:-len(".weight")], "bn": bn}
                rules += [(v.size, {"how": "conv_bn_weight", **r}), (v.shape[0], {"how": "conv_bn_bias", **r})]
    by_size: dict[int, list] = {}
    for size, rule in rules:
        by_size.setdefault(size, []).append((rule, lambda rule=rule: _apply(rule, floats)))
    return by_size


def make_template(model: onnx.ModelProto, state: dict[str, np.ndarray]) -> onnx.ModelProto:
    """The template of an exported `model`: a copy whose floating initializers are emptied (name,
    type and shape kept), each mapped to the one transform of `state` (the float32 state dict it
    was exported from) that gives its values. An initializer matched by none or by several is a
    ValueError: cut templates from weights whose tensors all differ (torch_utils.distinct_state)."""
    by_size = _candidates(state)
    template = onnx.ModelProto()
    template.CopyFrom(model)
    weights: dict[str, dict] = {}
    for init in template.graph.initializer:
        if init.data_type != onnx.TensorProto.FLOAT:
            continue  # shapes and indices: the graph's own constants
        a = numpy_helper.to_array(init)
        rules = by_size.get(int(a.size), [])
        # copies first; the folded transforms are computed only for what no copy explains
        found = [r for r, make in rules if r["how"] == "copy" and _close(make(), a)]
        if not found:
            found = [r for r, make in rules if r["how"] != "copy" and _close(make(), a)]
        if len(found) != 1:
            raise ValueError(f"initializer {init.name} {tuple(a.shape)}: {len(found)} tensors of the weights match it "
                             f"({found[:3]}); a template needs exactly one")
        weights[init.name] = found[0]
        dims = list(init.dims)
        name = init.name
        init.Clear()
        init.name, init.data_type = name, onnx.TensorProto.FLOAT
        init.dims.extend(dims)
    props = {p.key: p.value for p in template.metadata_props}
    props[TEMPLATE_KEY] = json.dumps({"weights": weights})
    del template.metadata_props[:]
    onnx.helper.set_model_props(template, props)
    return template


def save_template(template: onnx.ModelProto, path: Path) -> Path:
    """Write a template (atomically: mrgpd.io.atomic_write_bytes)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, template.SerializeToString())
    return path


def fill_template(path: Path, state: dict[str, np.ndarray], where: str) -> bytes:
    """The ONNX file (serialised) of the template at `path` filled with the float32 state dict
    `state`: each weight initializer from its transform, the template's weight map left out of
    the metadata. Weights that do not fit the template (a tensor missing or of another size)
    are a one-line InputError naming `where`."""
    check_file(path, "ONNX template", MAX_TEMPLATE_BYTES)
    model = onnx.load_from_string(path.read_bytes())
    props = {p.key: p.value for p in model.metadata_props}
    try:
        weights = json.loads(props.pop(TEMPLATE_KEY))["weights"]
    except (KeyError, ValueError, TypeError):
        raise InputError(f"{path}: not an mrgpd ONNX template (no weight map)") from None
    for init in model.graph.initializer:
        rule = weights.get(init.name)
        if rule is None:
            continue
        try:
            value = np.asarray(_apply(rule, state), np.float32)
        except KeyError as e:
            raise InputError(f"{where}: has no tensor {e} that the ONNX graph needs (not these weights' network)") \
                from None
        dims = tuple(init.dims)
        if value.size != int(np.prod(dims)):
            raise InputError(f"{where}: tensor for {init.name} has {value.size} values, the graph needs {dims}")
        init.raw_data = np.ascontiguousarray(value.reshape(dims), "<f4").tobytes()
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, props)
    return model.SerializeToString()


__all__ = ["template_key", "template_name", "shipped_template", "make_template", "save_template", "fill_template",
           "SHIPPED_TEMPLATES", "TRANSFORMS"]
