"""One module per `mrgpd` subcommand: `add_arguments(parser)` and `run(args, cfg) -> int`."""
