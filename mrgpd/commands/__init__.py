"""One module per `mrgpd` subcommand: `add_arguments(parser)` and `run(args, cfg) -> int`.

The parser imports every one of them (mrgpd.cli), so each imports what only its work needs
(torch, PyBullet, Open3D, OpenCV, the stages) inside `run`: `mrgpd --help` loads none of it.
"""
