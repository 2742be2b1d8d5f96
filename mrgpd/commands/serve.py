"""`mrgpd serve --host 127.0.0.1 --port 8080`: the planner service (docs/FORMATS.md)."""
from __future__ import annotations

import signal

from .common import add_gripper_argument, apply_gripper_argument


def add_arguments(p) -> None:
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)

    add_gripper_argument(p)


def _stop(signum, frame) -> None:
    raise KeyboardInterrupt


def run(args, cfg) -> int:
    from ..service import GraspService, make_server

    # Ctrl-C and SIGTERM (docker stop, systemd) end the service cleanly, also when it was started
    # in the background of a script, where SIGINT arrives ignored and Python keeps it so.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _stop)
    cfg = apply_gripper_argument(args, cfg)
    service = GraspService(cfg)
    server = make_server(service, args.host, args.port)
    print(f"mrgpd serve: listening on http://{args.host}:{server.server_address[1]} "
          "(POST /v1/grasps, GET /v1/health, GET /openapi.json)", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0
