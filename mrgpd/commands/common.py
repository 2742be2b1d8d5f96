"""Pieces the subcommands share: JSON output, side-file names, target parsing, stage flags."""
from __future__ import annotations

import argparse
import fcntl
import json
import os
import tempfile
from pathlib import Path

from ..config import MAX_SCENE_OBJECTS, Config, parse_workspace, with_values
from ..errors import InputError
from ..gripper import GripperGeometry


def add_pipeline_arguments(p) -> None:
    """--segmenter, --no-screening, --no-table-prior: the stage choices detect, evaluate, sim-trials and demo share."""
    p.add_argument("--segmenter", choices=("maskrcnn", "oracle", "geometric"), default=None,
                   help="segmentation.kind for this run (default from the config: maskrcnn)")
    p.add_argument("--no-screening", action="store_true", help="assign grasps to the nearest object instead")
    p.add_argument("--no-table-prior", action="store_true",
                   help="withhold a stated table height (camera.json's, the simulator's, perception.table_height): "
                        "depth is taken as measured, not calibrated against the table (perception.table_prior=false)")
    p.add_argument("--workspace", default=None, metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                   help="world-frame box (m) grasp targets must lie in; points outside stay obstacles "
                        "(perception.workspace)")
    add_gripper_argument(p)


def add_moved_flags(p, moved: dict[str, str]) -> None:
    """Flags that became config keys ({"--lr": "train_seg.lr"}): hidden, and using one is the one-line
    error naming its key, not argparse's 'unrecognized arguments'."""
    class Moved(argparse.Action):
        def __call__(self, parser, namespace, values, option_string=None):
            parser.error(f"{option_string} is now a config key: --set {moved[option_string]}={values}")

    for flag in moved:
        p.add_argument(flag, action=Moved, help=argparse.SUPPRESS)


def add_gripper_argument(p) -> None:
    p.add_argument("--gripper", default=None, metavar="NAME|FILE.yaml",
                   help="the hand (the config's gripper): a preset of configs/gripper (panda, robotiq_2f85, "
                        "robotiq_2f140, generic) or a gripper YAML file")


def apply_gripper_argument(args, cfg: Config) -> Config:
    """`cfg` with --gripper as its gripper, checked now (a bad file is a one-line error before any work)."""
    if not getattr(args, "gripper", None):
        return cfg
    GripperGeometry.load(args.gripper)
    return with_values(cfg, {"gripper": args.gripper}, "--gripper")


def apply_pipeline_arguments(args, cfg: Config) -> Config:
    """`cfg` with --segmenter, --no-screening, --no-table-prior, --gripper and --workspace applied."""
    values: dict = {}
    if args.segmenter:
        values["segmentation.kind"] = args.segmenter
    if args.no_screening:
        values["screening.enabled"] = False
    if getattr(args, "no_table_prior", False):
        values["perception.table_prior"] = False
    cfg = apply_gripper_argument(args, cfg)
    if getattr(args, "workspace", None):
        values["perception.workspace"] = parse_workspace(args.workspace, "--workspace")
    return with_values(cfg, values, "the command line")


def parse_targets(text: str | None):
    """'mug' -> 'mug'; 'mug,bowl' -> ['mug', 'bowl'] (a grasping order); None -> None.
    A --target that names nothing ('', ',,') is an error, not "every object"."""
    if text is None:
        return None
    parts = [t.strip() for t in text.split(",")]
    if not text.strip() or not all(parts):
        raise InputError(f"--target {text!r}: expected a class name or a comma list of class names "
                         "(no empty names)")
    return parts[0] if len(parts) == 1 else parts


def check_scene_objects(n: int) -> None:
    """--objects: objects per simulated scene, 1 to MAX_SCENE_OBJECTS (record, sim-trials)."""
    if not 1 <= n <= MAX_SCENE_OBJECTS:
        raise InputError(f"--objects {n}: must be between 1 and {MAX_SCENE_OBJECTS} (the workspace holds no more)")


def check_output_path(path, flag: str, folder: bool = False) -> Path | None:
    """Check, before any work, that an output can be written: not '', not a folder (a file is
    wanted) or not a file (`folder=True`), and its nearest existing parent a writable folder
    (missing folders below it are made when writing). None passes (the output was not asked for)."""
    if path is None:
        return None
    if not str(path).strip():
        raise InputError(f"{flag}: empty path")
    p = Path(path)
    if folder:
        if p.exists() and not p.is_dir():
            raise InputError(f"{flag} {p}: exists and is not a folder")
    elif p.is_dir():
        raise InputError(f"{flag} {p}: is a folder; give a file path")
    parent = p if folder and p.exists() else p.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"{flag} {p}: {parent} is a file, not a folder")
    if not _can_create_in(parent):
        raise InputError(f"{flag} {p}: cannot write in {parent} (permission denied)")
    return p


def _can_create_in(folder: Path) -> bool:
    """True when a file can be made in `folder`, found by making (and removing) one: os.access
    answers yes to root everywhere, also on file systems where nothing can be created (sysfs, a
    read-only mount)."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".mrgpd-write-check-", dir=folder)
    except OSError:
        return False
    os.close(fd)
    os.unlink(probe)
    return True


class OutputLock:
    """An exclusive lock on an output (a lock file `OUT.lock` beside it, flock'ed), so two runs
    writing one output are refused with a clear error instead of overwriting each other. The
    kernel drops the lock when the holder dies, even by SIGKILL: a stale file does not block."""

    def __init__(self, output, flag: str) -> None:
        self.path = sidecar_path(output, ".lock")
        self.flag, self.output = flag, output
        self.fd: int | None = None

    def __enter__(self) -> "OutputLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise InputError(f"{self.flag} {self.output}: another run (pid {holder}) is writing this output "
                             f"(lock {self.path})") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self.fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            self.path.unlink(missing_ok=True)
            os.close(self.fd)
            self.fd = None


def sidecar_path(json_out: str | Path, suffix: str) -> Path:
    """A side file beside a JSON result (docs/FORMATS.md): r.json -> r<suffix> (e.g. r.attempts.jsonl)."""
    p = Path(json_out)
    return p.with_name((p.stem if p.suffix == ".json" else p.name) + suffix)


def write_json(path: str | Path, doc: dict) -> Path:
    """Write JSON atomically (a reader never sees half a file)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    from ..io import atomic_write_bytes  # here: mrgpd.io loads OpenCV, which `mrgpd --help` does not need

    atomic_write_bytes(p, json.dumps(doc, indent=1).encode())
    return p


def config_dict(cfg: Config) -> dict:
    return cfg.to_dict()


def plan_of(result):
    """A PipelineResult as the trial loop's `Plan` (mrgpd.eval.trials)."""
    from ..eval.trials import Plan  # here: the trial loop loads PyBullet, which most subcommands do not need

    return Plan(result.grasps, result.grasps_depth_tolerant, result.labels(), result.timing_s, result)


def pipeline_plan(cfg: Config, target=None):
    """The trial loop's planner factory (eval.trials.PlannerFactory): a GraspPipeline built from
    `cfg`, planning for `target`. Module-level, so that spawned trial workers can import it."""
    from ..pipeline import GraspPipeline

    pipeline = GraspPipeline(cfg)
    return lambda frame: plan_of(pipeline.run(frame, target))
