"""Training the Mask R-CNN segmenter: from scratch or resumed, bf16 autocast, checkpoints, logs.

`train_segmentation(opts, cfg)` runs the loop behind `mrgpd train-seg`:

- AdamW (`cfg.train_seg`) with a linear warm-up and a cosine decay to 10 % over `opts.steps` (the absolute
  final step: resuming with a larger `steps` continues the schedule from where it is);
- forward passes under bf16 autocast on CPU (`cfg.runtime.precision`), or on CUDA when
  present; gradients clipped (training from scratch has early spikes);
- a checkpoint `OUT/last.pt` every `checkpoint_every` steps, at the end and on
  SIGTERM/Ctrl-C, written atomically (model, optimiser, step, classes, RNG state);
- `OUT/log.jsonl`: one line of losses per `log_every` steps, and one line of held-out
  metrics (`evaluate_segmentation`) per `val_every` steps when a validation set is given;
- `export_weights` writes the fp16 weights that ship in `mrgpd/weights/`.

The data order and augmentation depend only on `cfg.train_seg.seed` and the step (see
`datasets.SegmentationDataset`), so a resumed run sees what an uninterrupted one would.

A resumed network keeps its architecture and classes; with `opts.adapt` it takes the config's
input mode (`segmentation.input`) and `opts.class_names` instead (`adapt_state_dict`: the
first convolution widened or re-made, the class heads' rows matched by class name), e.g.
the shipped rgb weights continued as rgbd with the generic "object" class added. The
optimiser, the step count and the learning-rate schedule then start afresh.
"""
from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..config import Config, with_values
from ..errors import InputError
from ..io import append_text, atomic_write_text, list_scenes, object_set_folders, read_configured_scene
from ..progress import progress_bar
from ..torch_utils import autocast, fp32_state, load_file, pick_device, save_atomic
from . import GENERIC_CLASS
from .datasets import (Augment, CocoSource, SceneFolderSource, SegmentationDataset, collate, object_set_class_names,
                       scene_class_names)
from .inputs import channel_names
from .maskrcnn import (ARCH_KEYS, WEIGHTS_FORMAT, MaskRCNNSegmenter, arch_from_config, build_maskrcnn,
                       check_input_mode, full_arch, maskrcnn_with_weights, save_weights)
from .metrics import evaluate_segmentation
from .oracle import OracleSegmenter
from .roi_align import use_trainable_roi_align

CHECKPOINT_FORMAT = "mrgpd-seg-checkpoint-v1"


@dataclass
class TrainOptions:
    """What `mrgpd train-seg` was asked to do (paths are strings, for the JSON log)."""

    data: list = field(default_factory=list)   # dataset folders of recorded scenes
    coco: str | None = None                     # COCO instance JSON ...
    images: str | None = None                   # ... and its image folder
    out: str = "runs/seg"
    steps: int = 6000                           # absolute final step
    resume: str | None = None                   # a checkpoint or an exported weights file
    val: list = field(default_factory=list)    # held-out dataset folders
    workers: int = 0                            # data-loading processes
    export: str | None = None                   # write fp16 weights here at the end
    time_limit_s: float = 0.0                   # stop cleanly after the step that passes this (0: none)
    class_names: list | None = None
    adapt: bool = False                         # resumed network to the config's input and these classes


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Multiplier of the base learning rate at `step` (0-based): linear warm-up, cosine to 0.1."""
    if step < warmup:
        return (step + 1) / warmup
    t = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * t))


# Steps a checkpoint may have run: 10^7 is months of CPU training (train-seg runs 6,000 by default).
MAX_CHECKPOINT_STEP = 10 ** 7


def _checked_fields(ck: dict, path) -> None:
    """A one-line InputError naming the file and the field for a checkpoint or weights file whose
    format tag is right but whose fields are not what train-seg writes (a crafted or damaged file)."""
    where = f"{path}: field"
    tensors = "state_dict" if ck["format"] == WEIGHTS_FORMAT else "model"
    state = ck.get(tensors)
    if not isinstance(state, dict) or not state or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise InputError(f"{where} '{tensors}': expected a mapping of parameter names to tensors")
    names = ck.get("class_names")
    if (not isinstance(names, list) or not 1 <= len(names) <= 1000 or len(set(map(str, names))) != len(names)
            or not all(isinstance(n, str) and n.strip() for n in names)):
        raise InputError(f"{where} 'class_names': expected a list of 1 to 1000 distinct class names")
    arch = ck.get("arch")
    if not isinstance(arch, dict) or any(k not in ARCH_KEYS for k in arch):
        raise InputError(f"{where} 'arch': expected a mapping of {', '.join(ARCH_KEYS)}")
    with_values(Config(), {f"segmentation.{k}": v for k, v in arch.items()}, f"{path}: field 'arch'")
    extra = ck.get("extra", {}) if ck["format"] == WEIGHTS_FORMAT else ck
    if not isinstance(extra, dict):
        raise InputError(f"{where} 'extra': expected a mapping")
    step = extra.get("step", 0)
    if isinstance(step, bool) or not isinstance(step, int) or not 0 <= step <= MAX_CHECKPOINT_STEP:
        raise InputError(f"{where} 'step': expected an integer from 0 to {MAX_CHECKPOINT_STEP}, got {step!r}")
    if ck["format"] == WEIGHTS_FORMAT:
        return
    if "step" not in ck:
        raise InputError(f"{where} 'step': missing")
    options = ck.get("options")
    if options is not None:  # the run that wrote it stopped at or before its own final step
        final = options.get("steps") if isinstance(options, dict) else None
        if isinstance(final, bool) or not isinstance(final, int) or step > final:
            raise InputError(f"{where} 'step': {step} is past the run's final step ({final!r} in 'options')")
    opt = ck.get("optimizer")
    if opt is not None and not (isinstance(opt, dict) and isinstance(opt.get("state"), dict)
                                and isinstance(opt.get("param_groups"), list)):
        raise InputError(f"{where} 'optimizer': expected an optimiser state (state, param_groups) or none")
    rng = ck.get("torch_rng")
    if rng is not None and not (isinstance(rng, torch.Tensor) and rng.dtype == torch.uint8 and rng.ndim == 1):
        raise InputError(f"{where} 'torch_rng': expected torch's random state (a uint8 tensor) or none")
    if ck.get("last_val") is not None and not isinstance(ck["last_val"], dict):
        raise InputError(f"{where} 'last_val': expected a mapping of metrics or none")


def load_checkpoint(path: str | Path) -> dict:
    """A training checkpoint or an exported weights file, as {'model', 'class_names', 'arch', 'step', ...};
    its fields checked (types, ranges) before anything is built from them."""
    ck = load_file(path, (CHECKPOINT_FORMAT, WEIGHTS_FORMAT), "segmentation checkpoint",
                   "make one with `mrgpd train-seg`")
    _checked_fields(ck, path)
    if ck["format"] == CHECKPOINT_FORMAT:
        return ck
    return {"model": fp32_state(ck["state_dict"]), "class_names": ck["class_names"], "arch": ck["arch"],
            "step": int(ck.get("extra", {}).get("step", 0)), "optimizer": None}


def export_weights(checkpoint: str | Path, out: str | Path) -> Path:
    """Write the fp16 weights file of a training checkpoint (what ships in mrgpd/weights/)."""
    ck = load_checkpoint(checkpoint)
    cfg = with_values(Config(), {f"segmentation.{k}": v for k, v in ck["arch"].items()}, str(checkpoint))
    model = maskrcnn_with_weights(len(ck["class_names"]) + 1, cfg.segmentation, ck["arch"], ck["model"],
                                  str(checkpoint))
    return _export_model(model, ck["class_names"], ck["arch"], int(ck["step"]), ck.get("last_val"), checkpoint, out)


def _export_model(model, class_names: list[str], arch: dict, step: int, val, checkpoint, out: str | Path) -> Path:
    """The fp16 weights file of a network in memory, saved at `step` of the run in `checkpoint`."""
    save_weights(out, model, class_names, arch, extra={"step": step, "val": val, "checkpoint": str(checkpoint)})
    return Path(out)


def training_class_names(opts: TrainOptions, cfg: Config) -> list[str]:
    """Classes to train on: the object set's (`cfg.sim.object_set`, via mrgpd.sim.objects) when
    the data are recorded scenes; else the COCO categories; else those found in the data; in
    each case with the generic class last (every other shape is trained as it)."""
    names: list[str] = []
    if opts.data:
        names = object_set_class_names(cfg) or scene_class_names(opts.data)
    elif opts.coco and opts.images:
        names = CocoSource(opts.coco, opts.images).class_names
    return [n for n in names if n != GENERIC_CLASS] + [GENERIC_CLASS] if names else []


#: state-dict keys whose first dimension runs over the classes (4 rows a class for box deltas)
CLASS_ROWS = {"roi_heads.box_predictor.cls_score.weight": 1, "roi_heads.box_predictor.cls_score.bias": 1,
              "roi_heads.box_predictor.bbox_pred.weight": 4, "roi_heads.box_predictor.bbox_pred.bias": 4,
              "roi_heads.mask_predictor.mask_fcn_logits.weight": 1, "roi_heads.mask_predictor.mask_fcn_logits.bias": 1}
FIRST_CONV = "backbone.body.stem.conv.weight"


def adapt_state_dict(new_state: dict, old_state: dict, old_arch: dict, new_arch: dict, old_classes: list[str],
                     new_classes: list[str]) -> dict:
    """`old_state` carried into a network of `new_arch` / `new_classes` whose fresh state is
    `new_state`: equal tensors copied; the first convolution's input channels matched by name
    (colour to colour, depth to depth), new ones zero when some were kept, else fresh; class
    rows matched by class name (background to background), new classes fresh."""
    out = dict(new_state)
    old_ch = channel_names(full_arch(old_arch)["input"], full_arch(old_arch)["depth_normals"])
    new_ch = channel_names(full_arch(new_arch)["input"], full_arch(new_arch)["depth_normals"])
    old_rows = {n: i for i, n in enumerate(["__background__"] + list(old_classes))}
    new_rows = ["__background__"] + list(new_classes)
    for k, v in old_state.items():
        if k not in out:
            continue
        if out[k].shape == v.shape and k not in CLASS_ROWS and k != FIRST_CONV:
            out[k] = v.clone()
        elif k == FIRST_CONV:
            w = out[k].clone()
            kept = [(j, old_ch.index(n)) for j, n in enumerate(new_ch) if n in old_ch]
            if kept:
                w.zero_()
                for j, i in kept:
                    w[:, j] = v[:, i]
            out[k] = w
        elif k in CLASS_ROWS:
            per = CLASS_ROWS[k]
            w = out[k].clone()
            for j, name in enumerate(new_rows):
                i = old_rows.get(name)
                if i is not None:
                    w[j * per:(j + 1) * per] = v[i * per:(i + 1) * per]
            out[k] = w
        else:
            raise InputError(f"--adapt: {k} has shape {tuple(v.shape)} in the checkpoint but "
                             f"{tuple(out[k].shape)} in the network asked for (only the input mode and "
                             "classes can change)")
    return out


def ds_size(sources: list) -> int:
    return int(sum(len(s) for s in sources))


def build_sources(opts: TrainOptions, class_names: list[str], cfg: Config) -> list:
    sources = []
    if opts.data:
        sources.append(SceneFolderSource(opts.data, class_names, object_set_folders(cfg.sim.object_set)))
    if opts.coco:
        if not opts.images:
            raise InputError("--coco needs --images (the folder its file_name entries are relative to)")
        sources.append(CocoSource(opts.coco, opts.images, class_names))
    if not sources:
        raise InputError("train-seg: give training data with --data DIR and/or --coco FILE.json --images DIR")
    return sources


def validation_scenes(val_dirs: list[str], max_scenes: int) -> list[Path]:
    """`max_scenes` scenes spread evenly over all scenes of `val_dirs` (a fixed subset)."""
    scenes = [s for d in val_dirs for s in list_scenes(d)]
    if len(scenes) <= max_scenes:
        return scenes
    return [scenes[int(i)] for i in np.linspace(0, len(scenes) - 1, max_scenes).round()]


def validate(model, class_names: list[str], cfg: Config, scenes: list[Path]) -> dict:
    """Held-out metrics of `model` (put in eval mode) on the scene folders `scenes`."""
    seg = MaskRCNNSegmenter(cfg, model=model, class_names=class_names)
    oracle = OracleSegmenter()
    preds, gts = [], []
    t0 = time.perf_counter()
    for path in scenes:
        frame = read_configured_scene(path, cfg)
        preds.append(seg.segment(frame))
        gts.append(oracle.segment(frame))
    metrics = evaluate_segmentation(preds, gts, class_names)
    metrics["seconds_per_image"] = (time.perf_counter() - t0) / max(1, len(gts))
    return metrics


class _StopFlag:
    """While training runs: SIGTERM is a clean stop (checkpoint, then exit); SIGUSR1 asks for
    every core (`threads` = os.cpu_count(), an idle machine), SIGUSR2 for one (work beside it),
    taken between steps. Thread counts change the speed, not the data or the schedule."""

    def __init__(self) -> None:
        self.stop = False
        self.threads: int | None = None
        self._old: dict = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGUSR1, signal.SIGUSR2):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if signum == signal.SIGTERM:
            self.stop = True
        else:
            self.threads = (os.cpu_count() or 1) if signum == signal.SIGUSR1 else 1

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def input_scale_at(step: int, total_steps: int, cfg: Config) -> float:
    """Progressive resizing: the fraction of the input size step `step` (0-based) trains at:
    `train_seg.low_res_scale` before the schedule's last `full_size_steps`, 1 in them."""
    ts = cfg.train_seg
    return 1.0 if step >= total_steps - ts.full_size_steps else float(ts.low_res_scale)


def set_input_scale(model, seg, scale: float) -> None:
    """The network's internal resize to `scale` of `seg.input_width x input_height` (boxes and
    masks of the targets follow it); 1 is the size it runs at."""
    model.transform.min_size = (max(32, round(min(seg.input_width, seg.input_height) * scale)),)
    model.transform.max_size = max(32, round(max(seg.input_width, seg.input_height) * scale))


def _network_to_train(opts: TrainOptions, cfg: Config, ck: dict | None, adapting: bool) -> tuple[list[str], dict]:
    """(class names, architecture) of the network this run trains: a resumed checkpoint's own; an
    adapted one's with the config's input mode and the training classes; else the config's."""
    class_names = list(ck["class_names"]) if ck and not adapting else list(opts.class_names or [])
    if not class_names:
        raise InputError("train-seg: no class names (give --classes, or data whose objects.json name classes)")
    if ck and not adapting:
        check_input_mode(ck["arch"], cfg.segmentation, f"--resume {opts.resume}")
    if not adapting:
        return class_names, (full_arch(ck["arch"]) if ck else arch_from_config(cfg.segmentation))
    old_arch = full_arch(ck["arch"])
    if old_arch["weight_std"] != cfg.segmentation.weight_std:
        raise InputError(f"--adapt: --resume {opts.resume} has weight_std={old_arch['weight_std']}; "
                         "it cannot be switched on a trained network")
    return class_names, dict(old_arch, **{k: v for k, v in full_arch(arch_from_config(cfg.segmentation)).items()
                                          if k in ("input", "depth_normals", "depth_range")})


def _model_and_optimizer(opts: TrainOptions, cfg: Config, ck: dict | None, adapting: bool, class_names: list[str],
                         arch: dict, device) -> tuple:
    """(model in train mode on `device`, AdamW, its parameters, first step): from the checkpoint
    (weights, optimiser, torch RNG) when resuming; an adapted network is a new run from step 0."""
    start = 0
    if ck and not adapting:  # the checkpoint's tensors, without initialising a network to overwrite
        model = maskrcnn_with_weights(len(class_names) + 1, cfg.segmentation, arch, ck["model"],
                                      f"--resume {opts.resume}")
        start = int(ck["step"])
    else:
        model = build_maskrcnn(len(class_names) + 1, cfg.segmentation, arch)
        if ck:  # an adapted network is a new run: its steps, warm-up and schedule count from 0
            model.load_state_dict(adapt_state_dict(model.state_dict(), ck["model"], ck["arch"], arch,
                                                   ck["class_names"], class_names))
    use_trainable_roi_align(model)
    model.to(device).train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = make_optimizer(params, cfg)
    try:  # shapes load_checkpoint cannot know: the optimiser's groups, the RNG state's size
        if ck and ck.get("optimizer") and not adapting:
            opt.load_state_dict(ck["optimizer"])
        if ck and ck.get("torch_rng") is not None and not adapting:
            torch.set_rng_state(ck["torch_rng"])
    except (ValueError, RuntimeError, KeyError, TypeError) as e:
        raise InputError(f"--resume {opts.resume}: fields 'optimizer'/'torch_rng' do not fit this network "
                         f"({str(e).splitlines()[0][:200] if str(e) else type(e).__name__})") from None
    return model, opt, params, start


def make_optimizer(params: list, cfg: Config) -> torch.optim.AdamW:
    """AdamW of `cfg.train_seg`, fused: one kernel over all parameters instead of a dozen
    element-wise passes each (0.28 -> 0.04 s a step on a 1-thread CPU; the same state, so
    checkpoints of the unfused optimiser resume into it)."""
    return torch.optim.AdamW(params, lr=cfg.train_seg.lr, weight_decay=cfg.train_seg.weight_decay, fused=True)


def _training_data(opts: TrainOptions, cfg: Config, class_names: list[str], arch: dict, start: int) -> tuple:
    """(loader of the batches of steps start..opts.steps, data summary for the log, validation
    scenes). The item of each step is fixed by the seed, so a resumed run sees what an
    uninterrupted one would."""
    sources = build_sources(opts, class_names, cfg)
    val_scenes = validation_scenes(opts.val, cfg.train_seg.val_scenes) if opts.val else []
    data_info = {"train_images": ds_size(sources), "skipped_scenes": sum(getattr(s, "skipped", 0) for s in sources),
                 "val_scenes": len(val_scenes), "start_step": start}
    seg, batch = cfg.segmentation, cfg.train_seg.batch
    ds = SegmentationDataset(sources, seg.input_width, seg.input_height,
                             augment=Augment(), seed=cfg.train_seg.seed, length=max(opts.steps, start) * batch,
                             input_mode=arch.get("input", "rgb"), depth_normals=arch.get("depth_normals", False),
                             depth_range=arch.get("depth_range", seg.depth_range),
                             cache_dir=seg.train_cache or None)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch, collate_fn=collate,
                                         sampler=range(start * batch, opts.steps * batch),
                                         # its own generator: the loader's base seed is not drawn from the
                                         # global RNG, which a resumed run restores to the step it stopped at
                                         generator=torch.Generator().manual_seed(cfg.train_seg.seed),
                                         num_workers=opts.workers, persistent_workers=opts.workers > 0)
    return loader, data_info, val_scenes


def _train_step(model, opt, params, images, targets, step: int, total_steps: int, cfg: Config,
                device) -> tuple[float, dict, float]:
    """One optimiser step on a batch (step is the 0-based index of this step): (loss, its terms,
    gradient norm before clipping). A non-finite loss stops the run with a RuntimeError."""
    images = [im.to(device) for im in images]
    targets = [{k: v.to(device) for k, v in t.items()} for t in targets]
    set_input_scale(model, cfg.segmentation, input_scale_at(step, total_steps, cfg))
    with autocast(device, cfg.runtime.precision):
        losses = model(images, targets)
    loss = sum(v.float() for v in losses.values())
    if not torch.isfinite(loss):
        raise RuntimeError(f"step {step + 1}: loss is {float(loss)} ({ {k: float(v) for k, v in losses.items()} })")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.train_seg.clip_grad)
    for group in opt.param_groups:  # the schedule is a function of the step alone
        group["lr"] = cfg.train_seg.lr * lr_factor(step, cfg.train_seg.warmup, total_steps)
    opt.step()
    return float(loss.detach()), {k: float(v.detach()) for k, v in losses.items()}, float(grad_norm)


def train_segmentation(opts: TrainOptions, cfg: Config, progress: bool = True) -> dict:
    """Train; returns {'step', 'checkpoint', 'last_losses', 'val', 'seconds_per_step', ...}."""
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    device = pick_device(cfg.runtime.device)
    ck = load_checkpoint(opts.resume) if opts.resume else None
    adapting = bool(ck and opts.adapt)
    if ck and not adapting and opts.steps <= int(ck["step"]):  # nothing left to train: export only
        result = {"step": int(ck["step"]), "checkpoint": str(opts.resume), "last_losses": {},
                  "val": ck.get("last_val"), "seconds_per_step": 0.0, "class_names": ck["class_names"]}
        if opts.export:
            result["exported"] = str(export_weights(opts.resume, opts.export))
        return result
    class_names, arch = _network_to_train(opts, cfg, ck, adapting)
    # The network trained is the one the checkpoint describes.
    cfg = with_values(cfg, {f"segmentation.{k}": v for k, v in arch.items()}, "train-seg: the network's architecture")
    atomic_write_text(out / "config.yaml", cfg.to_yaml())
    atomic_write_text(out / "options.json", json.dumps(asdict(opts), indent=1))

    with torch.random.fork_rng(devices=[]):  # seeded here, global state untouched after
        torch.manual_seed(cfg.train_seg.seed)
        model, opt, params, start = _model_and_optimizer(opts, cfg, ck, adapting, class_names, arch, device)
        loader, data_info, val_scenes = _training_data(opts, cfg, class_names, arch, start)

        log_path = out / "log.jsonl"
        ckpt_path = out / "last.pt"
        last_val = ck.get("last_val") if ck else None
        step = start
        last_losses: dict = {}
        t_start = time.perf_counter()
        window_t, window_n = time.perf_counter(), 0

        saved_step = start

        def save() -> None:
            nonlocal saved_step
            saved_step = step
            save_atomic({"format": CHECKPOINT_FORMAT, "model": model.state_dict(), "optimizer": opt.state_dict(),
                         "step": step, "class_names": class_names, "arch": arch, "last_val": last_val,
                         "torch_rng": torch.get_rng_state(), "options": asdict(opts)}, ckpt_path)

        def log(entry: dict) -> None:
            append_text(log_path, json.dumps(entry) + "\n")

        log({"step": start, "data": data_info, "time": time.time()})
        bar = progress_bar(opts.steps, "train-seg", "step", initial=start, enabled=progress)
        with _StopFlag() as flag:
            try:
                for images, targets in loader:
                    loss, last_losses, grad_norm = _train_step(model, opt, params, images, targets, step,
                                                               opts.steps, cfg, device)
                    step += 1
                    window_n += 1
                    bar.update(1)
                    bar.set_postfix(loss=f"{loss:.3f}")
                    if step % cfg.train_seg.log_every == 0:
                        now = time.perf_counter()
                        log({"step": step, "loss": float(loss), **last_losses, "grad_norm": float(grad_norm),
                             "lr": opt.param_groups[0]["lr"], "seconds_per_step": (now - window_t) / window_n,
                             "time": time.time()})
                        window_t, window_n = now, 0
                    if opts.val and (step % cfg.train_seg.val_every == 0 or step == opts.steps):
                        set_input_scale(model, cfg.segmentation, 1.0)
                        model.eval()
                        last_val = validate(model, class_names, cfg, val_scenes)
                        model.train()
                        log({"step": step, "val": last_val, "time": time.time()})
                        window_t, window_n = time.perf_counter(), 0  # validation time is not step time
                    if step % cfg.train_seg.checkpoint_every == 0:
                        save()
                    if flag.threads is not None:
                        torch.set_num_threads(flag.threads)
                        flag.threads = None
                    if opts.time_limit_s and time.perf_counter() - t_start > opts.time_limit_s:
                        log({"step": step, "stopped": "time limit", "time": time.time()})
                        break
                    if flag.stop:
                        break
            except KeyboardInterrupt:
                pass
            finally:
                bar.close()
                if step > saved_step:  # not again when the last step's checkpoint was just written
                    save()
    elapsed = time.perf_counter() - t_start
    result = {"step": step, "checkpoint": str(ckpt_path), "last_losses": last_losses, "val": last_val,
              "seconds_per_step": elapsed / max(1, step - start), "class_names": class_names}
    if opts.export:
        if step == start and (not ck or adapting):
            raise InputError("--export: nothing trained (and nothing resumed unchanged), so there are no weights to export")
        if step > start:  # the network just saved in last.pt, written from memory
            result["exported"] = str(_export_model(model, class_names, arch, step, last_val, ckpt_path, opts.export))
        else:
            result["exported"] = str(export_weights(opts.resume, opts.export))
    return result
