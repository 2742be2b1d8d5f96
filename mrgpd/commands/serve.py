"""`mrgpd serve --host 127.0.0.1 --port 8080`: the planner service (docs/FORMATS.md)."""
from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    from .common import add_gripper_argument

    add_gripper_argument(p)


def run(args, cfg) -> int:
    from ..service import GraspService, make_server
    from .common import apply_gripper_argument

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
