"""The `mrgpd` command (README.md, "The `mrgpd` command").

Each subcommand lives in `mrgpd/commands/<name>.py` with two functions:
`add_arguments(parser)` and `run(args, cfg) -> int`. This file only registers
them, loads the config (`--config`, repeated `--set`) and turns `InputError`
into a one-line message and exit code 2.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from .config import load_config
from .errors import InputError

# name -> (module under mrgpd.commands, one-line help)
SUBCOMMANDS = {
    "record": ("record", "render recorded RGB-D scenes with ground truth from the simulator"),
    "detect": ("detect", "grasps for one scene folder or point cloud"),
    "evaluate": ("evaluate", "offline evaluation over a folder of recorded scenes"),
    "sim-trials": ("sim_trials", "clutter-removal grasp trials in PyBullet"),
    "bench": ("bench", "benchmarks (bench grasp-stage: time the grasp stage on one cloud)"),
    "train-seg": ("train_seg", "train the Mask R-CNN segmenter"),
    "gen-grasp-data": ("gen_grasp_data", "make labelled grasp-image data for the scorer"),
    "train-scorer": ("train_scorer", "train the CNN grasp scorer"),
    "serve": ("serve", "the HTTP planner service"),
    "demo": ("demo", "a short simulated trial: what `make demo` runs"),
    "report": ("report", "an HTML report (rates with confidence intervals, figures) of sim-trials/evaluate results"),
}


def _load(module_name: str):
    return importlib.import_module(f"mrgpd.commands.{module_name}")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole command line; with `only` (a subcommand's name) only that subcommand's arguments
    are added, so that a run imports its own command module and not the other ten (a second of
    imports: torch, open3d, pybullet)."""
    parser = argparse.ArgumentParser(prog="mrgpd", description="MR-GPD grasp detection: Mask R-CNN + GPD.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--config", default=None, help="YAML config file (see configs/default.yaml)")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                       help="override one config value, e.g. --set candidates.num_samples=200 (repeatable)")
        if only is None or name == only:
            _load(module_name).add_arguments(p)
        p.set_defaults(_module=module_name)
    return parser


def _named_command(argv: list[str]) -> str:
    """The subcommand argv names (its first word that is one), else "" (help or an error follows)."""
    return next((a for a in argv if a in SUBCOMMANDS), "")


def _quiet_openmp() -> None:
    """OpenMP threads spin while waiting by default; on a shared 2-core machine that made torch
    20-70x slower. Must be set before torch loads, so here at the entry point (callers may override)."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


#: what the optional `train` extra installs (pyproject.toml): only training and the torch backend need it
TRAINING_STACK = ("torch", "torchvision")


def _needs_training_stack(e: ModuleNotFoundError) -> bool:
    return (e.name or "").split(".")[0] in TRAINING_STACK


def main(argv: list[str] | None = None) -> int:
    _quiet_openmp()
    argv = sys.argv[1:] if argv is None else list(argv)
    named = _named_command(argv)
    command = named or "?"
    try:
        parser = build_parser(named)
        args = parser.parse_args(argv)
        if not args.command:
            parser.print_help()
            return 2
        module = _load(args._module)
        cfg = load_config(args.config, args.overrides)
        return int(module.run(args, cfg) or 0)
    except InputError as e:
        print(f"mrgpd {command}: error: {e}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:
        if not _needs_training_stack(e):
            raise
        # Inference runs on ONNX Runtime without torch; training, the torch backend and the
        # exports need it (the `train` extra).
        print(f"mrgpd {command}: error: this needs {e.name.split('.')[0]}, which is not installed "
              f"(pip install 'mrgpd[train]', or runtime.backend=onnx for inference)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
