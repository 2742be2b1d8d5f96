"""Pieces the subcommands share: JSON output, side-file names, target parsing, stage flags."""
from __future__ import annotations

import argparse
import fcntl
import json
import os
import stat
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


# Seeds of the simulator's runs: 32-bit (what numpy's legacy generators and the attempts files
# take), and at most MAX_SEEDS base seeds in one --seeds, counted before any list is made.
MAX_SEED = 2 ** 32 - 1
MAX_SEEDS = 1000


def check_seed(seed: int, flag: str = "--seed") -> int:
    """A base seed, 0 to MAX_SEED; else a one-line InputError naming `flag`."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise InputError(f"{flag} {seed}: expected a seed from 0 to {MAX_SEED}")
    return seed


def check_scene_objects(n: int) -> None:
    """--objects: objects per simulated scene, 1 to MAX_SCENE_OBJECTS (record, sim-trials)."""
    if not 1 <= n <= MAX_SCENE_OBJECTS:
        raise InputError(f"--objects {n}: must be between 1 and {MAX_SCENE_OBJECTS} (the workspace holds no more)")


# Bytes of one name in an output path: the file systems' 255, less room for the longest side file
# name made from it (r.json -> r.attempts.jsonl, DIR -> DIR.attempts.jsonl at most).
MAX_OUTPUT_NAME_BYTES = 255 - len(".attempts.jsonl")
MAX_OUTPUT_PATH_BYTES = 4000  # Linux's PATH_MAX is 4096, with room for the side files


def _lstat(p: Path, flag: str, output: Path):
    """os.lstat(p), None where nothing is there; other failures (permission) a one-line InputError."""
    try:
        return os.lstat(p)
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as e:
        raise InputError(f"{flag} {output}: cannot use {p} ({e.strerror})") from None


def check_output_path(path, flag: str, folder: bool = False) -> Path | None:
    """Check, before any work, that an output can be written: not '', no name in it over
    MAX_OUTPUT_NAME_BYTES, not a folder (a file is wanted) or not a file (`folder=True`), not a
    symbolic link, device, FIFO or socket where a file is wanted (writing replaces a regular file
    only: mrgpd.io.atomic_write_bytes), and its nearest existing parent a writable folder
    (missing folders below it are made when writing). None passes (the output was not asked for)."""
    if path is None:
        return None
    if not str(path).strip():
        raise InputError(f"{flag}: empty path")
    if "\0" in str(path):
        raise InputError(f"{flag} {str(path)!r}: a path cannot hold a NUL character")
    p = Path(path)
    for part in p.parts:
        if len(os.fsencode(part)) > MAX_OUTPUT_NAME_BYTES:
            raise InputError(f"{flag}: the name {part[:40]}... is {len(os.fsencode(part))} bytes, over the limit of "
                             f"{MAX_OUTPUT_NAME_BYTES} (255 less room for side files)")
    if len(os.fsencode(str(p.absolute()))) > MAX_OUTPUT_PATH_BYTES:
        raise InputError(f"{flag}: the path is over {MAX_OUTPUT_PATH_BYTES} bytes long")
    st = _lstat(p, flag, p)
    if folder:
        if st is not None and not p.is_dir():  # a link to a folder is a folder here
            raise InputError(f"{flag} {p}: exists and is not a folder")
    elif st is not None:
        from ..io import check_replaceable  # lazy: mrgpd.io loads OpenCV, which `mrgpd --help` does not need

        check_replaceable(p, label=f"{flag} {p}")
    parent = p if folder and st is not None else p.parent
    while _lstat(parent, flag, p) is None:
        parent = parent.parent
    if stat.S_ISLNK(os.lstat(parent).st_mode) and not parent.exists():
        raise InputError(f"{flag} {p}: {parent} is a symbolic link to nothing")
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
    kernel drops the lock when the holder dies, even by SIGKILL: a stale file does not block.
    The lock file is never a symbolic link, device or FIFO, and a file there that is not a lock
    (more than a PID) is refused, not overwritten."""

    def __init__(self, output, flag: str) -> None:
        self.path = sidecar_path(output, ".lock")
        self.flag, self.output = flag, output
        self.fd: int | None = None

    def _refuse(self, problem: str) -> InputError:
        return InputError(f"{self.flag} {self.output}: the lock {self.path} {problem}")

    def _open(self) -> tuple[int | None, bool]:
        """(descriptor, made by us) of the lock file, opened without following a link; (None,
        False) when it vanished between two calls (a holder leaving)."""
        flags = os.O_RDWR | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
        try:
            return os.open(self.path, flags | os.O_CREAT | os.O_EXCL, 0o666), True
        except FileExistsError:
            pass
        except OSError as e:
            raise self._refuse(f"cannot be made ({e.strerror})") from None
        try:
            st = os.lstat(self.path)  # a device is refused before open(), which can act on one
        except FileNotFoundError:
            return None, False
        if stat.S_ISLNK(st.st_mode):
            raise self._refuse("is a symbolic link; refusing to follow it (its target would be overwritten)")
        if not stat.S_ISREG(st.st_mode):
            raise self._refuse("is a folder, device, FIFO or socket, not a lock file; refusing to use it")
        try:
            fd = os.open(self.path, flags)
        except FileNotFoundError:
            return None, False
        except OSError as e:
            raise self._refuse(f"cannot be opened ({e.strerror}); refusing to use it") from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):  # swapped since the lstat()
            os.close(fd)
            raise self._refuse("is not a regular file; refusing to use it")
        return fd, False

    def _names(self, fd: int) -> bool:
        """True when the lock path still names the file open as `fd`."""
        try:
            now = os.lstat(self.path)
        except FileNotFoundError:
            return False
        st = os.fstat(fd)
        return (now.st_dev, now.st_ino) == (st.st_dev, st.st_ino)

    def __enter__(self) -> "OutputLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(20):  # a holder leaving unlinks the file: hold the one the path names
            fd, made = self._open()
            if fd is None:
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise InputError(f"{self.flag} {self.output}: another run (pid {holder}) is writing this output "
                                 f"(lock {self.path})") from None
            if self._names(fd):
                break
            os.close(fd)
        else:
            raise self._refuse("keeps changing; another run is starting or leaving, try again")
        if not made:
            old = os.pread(fd, 64, 0).strip()
            if len(old) > 20 or (old and not old.isdigit()):  # a stale lock holds only a PID
                os.close(fd)
                raise self._refuse("exists and is not a lock file (it holds more than a PID); refusing to "
                                   "overwrite it")
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self.fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            if self._names(self.fd):  # never remove a file someone else put there since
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

    return Plan(result.grasps, result.grasps_depth_tolerant, result.labels(), result.timing_s, result,
                result.grasps_guarded_overshoot)


def pipeline_plan(cfg: Config, target=None):
    """The trial loop's planner factory (eval.trials.PlannerFactory): a GraspPipeline built from
    `cfg`, planning for `target`. Module-level, so that spawned trial workers can import it."""
    from ..pipeline import GraspPipeline

    pipeline = GraspPipeline(cfg)
    return lambda frame: plan_of(pipeline.run(frame, target))
