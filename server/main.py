"""``assent serve``: the console on one local port (FastAPI + the proxied viser view).

Authentication is always on. The operator token comes from ``--operator-token`` or
``ASSENT_OPERATOR_TOKEN``; without one a fresh token is generated and the login URL
(``http://127.0.0.1:8000/?token=…``) is printed once on standard output (never logged). A reviewer
token (``--reviewer-token`` / ``ASSENT_REVIEWER_TOKEN``) is optional. ``--allowed-host`` (or
``ASSENT_ALLOWED_HOSTS``, comma-separated) adds names the Host header may carry besides loopback.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="interface to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    parser.add_argument("--data-dir", type=Path, default=Path("./data"),
                        help="session store: SQLite database, frames and recordings (default ./data)")
    parser.add_argument("--database-url", default=None,
                        help="SQLAlchemy URL of another database, e.g. postgresql+psycopg://user@host/assent")
    parser.add_argument("--model", type=Path, default=None,
                        help="flap U-Net weights (default models/flap_unet.pt)")
    parser.add_argument("--no-viser", action="store_true", help="do not start the 3D view")
    parser.add_argument("--operator-token", default=None,
                        help="the operator's token (default: $ASSENT_OPERATOR_TOKEN, else a generated one, "
                             "printed in the login URL). Prefer the environment variable: a command line "
                             "is visible to other users of the machine")
    parser.add_argument("--reviewer-token", default=None,
                        help="the reviewer's token (default: $ASSENT_REVIEWER_TOKEN; none: no reviewer login)")
    parser.add_argument("--heartbeat-timeout", type=float, default=1.0,
                        help="hold-to-run halts when the controlling page's heartbeats stop for this long (s, default 1)")
    parser.add_argument("--sim-controls", action="store_true",
                        help="allow the simulator's controls over the API (POST /api/v1/sessions/{id}/sim/disturb "
                             "slides the flap or the thread: a scene that moves under a plan)")
    parser.add_argument("--allowed-host", action="append", default=[], metavar="NAME",
                        help="a Host name this console may be reached by besides loopback (repeatable; "
                             "also $ASSENT_ALLOWED_HOSTS, comma-separated)")


#: kernel send buffer of every connection (bytes; Linux doubles it). A fixed, modest size instead of
#: autotuning (up to 4 MiB per socket): a client that stops reading fills it within seconds, its
#: send queue then overflows and the hub disconnects it (server.hub) instead of the kernel
#: buffering megabytes for it
SEND_BUFFER = 256 * 1024


def listen_socket(host: str, port: int, send_buffer: int = SEND_BUFFER) -> socket.socket:
    """The listening socket; accepted connections inherit its SO_SNDBUF."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, int(send_buffer))
    sock.bind((host, port))
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def _is_loopback(host: str) -> bool:
    return host in ("127.0.0.1", "localhost", "::1") or host.startswith("127.")


def run(args: argparse.Namespace, configure=None) -> int:
    """Serve until interrupted. ``configure(settings)`` (optional) adjusts the settings before the
    app is built — ``assent bench page`` slows the retraction down this way."""
    import uvicorn

    from .app import create_app
    from .auth import TokenError, install_log_redaction, new_token
    from .settings import Settings
    from .store import StoreError

    # hand the GIL over every 1 ms (default 5 ms) so the control thread wakes on time while
    # perception and rendering threads compute
    sys.setswitchinterval(0.001)
    # the console before other work on the machine (here, before any thread starts: they inherit
    # it); its control thread above that (server.live); refused without CAP_SYS_NICE (logged)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from core.tasks import priority

    priority.set_thread_nice(priority.CONSOLE_NICE, "console")
    operator = args.operator_token or os.environ.get("ASSENT_OPERATOR_TOKEN") or None
    reviewer = args.reviewer_token or os.environ.get("ASSENT_REVIEWER_TOKEN") or None
    generated = operator is None
    if not args.heartbeat_timeout > 0:
        print("assent serve: --heartbeat-timeout must be positive", file=sys.stderr)
        return 2
    if generated:
        operator = new_token()
    hosts = [h.strip() for h in os.environ.get("ASSENT_ALLOWED_HOSTS", "").split(",") if h.strip()]
    hosts += [h.strip() for h in args.allowed_host if h.strip()]
    try:
        settings = Settings(data_dir=args.data_dir, database_url=args.database_url, viser=not args.no_viser,
                            operator_token=operator, reviewer_token=reviewer,
                            heartbeat_timeout_s=args.heartbeat_timeout, sim_controls=args.sim_controls)
        settings.allowed_hosts = tuple(dict.fromkeys([*settings.allowed_hosts, *hosts]))
        if args.host not in ("0.0.0.0", "::") and not _is_loopback(args.host):
            # listening on one other interface: its own address is a legitimate Host
            settings.allowed_hosts = tuple(dict.fromkeys([*settings.allowed_hosts, args.host]))
        if args.model is not None:
            if not args.model.is_file():
                print(f"assent serve: flap model {str(args.model)!r} does not exist", file=sys.stderr)
                return 2
            settings.model_path = args.model
        if configure is not None:
            configure(settings)
        app = create_app(settings)
    except (StoreError, TokenError) as e:
        print(f"assent serve: {e}", file=sys.stderr)
        return 2
    shown = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
    shown = f"[{shown}]" if ":" in shown else shown
    base = f"http://{shown}:{args.port}"
    if generated:
        print(f"Assent console: open {base}/?token={operator}\n"
              "  (a new operator token for this run; set ASSENT_OPERATOR_TOKEN to keep one)", flush=True)
    else:
        print(f"Assent console on {base}/  (sign in with the operator token)", flush=True)
    print(f"  API docs: {base}/docs · store: {args.data_dir} · allowed hosts: {', '.join(settings.allowed_hosts)}",
          flush=True)
    # no permessage-deflate on the websockets: the live channel's frames are JPEG (incompressible)
    # and deflating every message once per client, on the event loop, was what starved the
    # controller's release, heartbeats and e-stop behind 100 watchers (py-spy: 65 % of the loop)
    config = uvicorn.Config(app, host=args.host, port=args.port, log_level="info", ws="websockets",
                            ws_max_size=1 << 20, ws_per_message_deflate=False, server_header=False,
                            proxy_headers=False)
    install_log_redaction()  # after uvicorn configured its loggers: the access log prints query strings
    try:
        sock = listen_socket(args.host, args.port)
    except OSError as e:
        print(f"assent serve: cannot listen on {args.host}:{args.port}: {e.strerror or e}", file=sys.stderr)
        return 2
    uvicorn.Server(config).run(sockets=[sock])
    return 0
