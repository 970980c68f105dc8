"""`bpg serve`: options, the shared-secret rules, and start-up of one server or N workers."""

from __future__ import annotations

import argparse
import json
import signal
import socket
import sys
from pathlib import Path

from .. import default_model_path
from . import wire
from .server import CLOSING_EXTRA, PoseServer, bind_listener, is_loopback
from .server_sessions import shared_model_factory
from .server_workers import (
    MAX_WORKERS,
    WORKER_METRICS,
    read_parent_secret,
    run_workers,
    stop_when_parent_goes,
)

DEFAULT_PORT = wire.DEFAULT_PORT
MIN_SECRET_BYTES = 16


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default=str(default_model_path()),
                        help="ONNX model (default: the shipped model, "
                             "bpg.runtime.default_model_path())")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default loopback; any other address needs a "
                             "shared secret)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"TCP port (default {DEFAULT_PORT}; 0 = any free port)")
    parser.add_argument("--secret-file", type=Path, default=None,
                        help="file holding the shared secret every client must prove it "
                             f"knows (at least {MIN_SECRET_BYTES} bytes; surrounding "
                             "whitespace is stripped); required when --host is not loopback")
    parser.add_argument("--secret", default=None,
                        help="the shared secret itself (visible to other local users in the "
                             "process list: prefer --secret-file)")
    parser.add_argument("--max-sessions", type=int, default=8,
                        help="sessions (estimator states) held at once (default 8)")
    parser.add_argument("--idle-timeout", type=float, default=10.0,
                        help="seconds without a pose request before a session expires "
                             "(default 10)")
    parser.add_argument("--handshake-timeout", type=float, default=5.0,
                        help="seconds from connecting to WELCOME (default 5)")
    parser.add_argument("--frame-timeout", type=float, default=2.0,
                        help="seconds for a frame to arrive whole once its first byte has, "
                             "and for unread replies to drain (default 2)")
    parser.add_argument("--max-rate", type=float, default=240.0,
                        help="requests per second one connection may send (bursts of 16 "
                             "above it wait; default 240, 0 = unlimited)")
    parser.add_argument("--threads", type=int, default=1,
                        help="onnxruntime intra-op threads (default 1)")
    parser.add_argument("--convention", default="bpg", choices=wire.CONVENTIONS,
                        help="coordinate convention of the poses on the wire, in and out "
                             "(default bpg)")
    parser.add_argument("--height", type=float, default=None,
                        help="default body height in metres for every new session (a BODY "
                             "message overrides it per session); default: the model's skeleton")
    parser.add_argument("--arm-span", type=float, default=None,
                        help="default arm span in metres (with --height)")
    parser.add_argument("--workers", type=int, default=1,
                        help="server processes accepting on one listening socket, Linux only "
                             "(default 1); each holds its own sessions, up to --max-sessions "
                             "(docs/wire-format.md, 'Several workers')")
    # Internal: set by the parent of --workers N on each worker it starts.
    parser.add_argument("--worker-index", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--listen-fd", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--handoff-fds", default=None, help=argparse.SUPPRESS)


def _err(msg: str) -> int:
    print(f"bpg serve: {msg}", file=sys.stderr, flush=True)
    return 2


def load_secret(args: argparse.Namespace) -> bytes | None:
    """The secret from --secret-file or --secret (ValueError with the reason if unusable)."""
    if args.secret is not None and args.secret_file is not None:
        raise ValueError("give --secret or --secret-file, not both")
    if args.secret_file is not None:
        try:
            raw = args.secret_file.read_bytes().strip()
        except OSError as e:
            raise ValueError(f"cannot read --secret-file {args.secret_file}: {e}") from e
    elif args.secret is not None:
        raw = args.secret.encode("utf-8")
    else:
        return None
    if len(raw) < MIN_SECRET_BYTES:
        raise ValueError(f"the shared secret must be at least {MIN_SECRET_BYTES} bytes, got "
                         f"{len(raw)} (make one: python -c 'import secrets; "
                         "print(secrets.token_hex(16))')")
    return raw


def _raise_fd_limit(needed: int) -> None:
    """Lift the soft descriptor limit towards ``needed`` (accept pauses if it still runs out)."""
    try:
        import resource
    except ImportError:
        return
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < needed:
        target = needed if hard == resource.RLIM_INFINITY else min(needed, hard)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
        except (ValueError, OSError):
            target = soft
        if target < needed:
            print(f"bpg serve: note: the descriptor limit is {target}, below the {needed} "
                  "this configuration may use; when it runs out, new connections wait "
                  "(accept pauses) and connected clients are still served", file=sys.stderr)


def _secret_note(args: argparse.Namespace, secret: bytes | None) -> None:
    """One line about the secret, printed once the server can start (not before an error)."""
    if secret is None:
        print("bpg serve: note: no shared secret: any process on this machine can connect "
              "(use --secret-file to require one)", file=sys.stderr, flush=True)
    elif args.secret is not None:
        print("bpg serve: note: --secret is visible to other local users in the process "
              "list; --secret-file is not", file=sys.stderr, flush=True)


def _check_args(args: argparse.Namespace) -> str | None:
    if args.max_sessions < 1 or not 0 <= args.port <= 65535:
        return "need --max-sessions >= 1 and 0 <= --port <= 65535"
    for name in ("idle_timeout", "handshake_timeout", "frame_timeout"):
        v = getattr(args, name)
        if not (v > 0 and v < 1e6):
            return f"need 0 < --{name.replace('_', '-')} < 1e6 s, got {v!r}"
    if not 1 <= args.workers <= MAX_WORKERS:
        return f"need 1 <= --workers <= {MAX_WORKERS}"
    if args.arm_span is not None and args.height is None:
        return "--arm-span needs --height"
    if not 0 <= args.max_rate < 1e6:
        return "need 0 <= --max-rate < 1e6 (0 = unlimited)"
    return None


def run(args: argparse.Namespace) -> int:
    problem = _check_args(args)
    if problem:
        return _err(problem)
    worker = args.worker_index is not None
    handoff = None
    early: list[int] = []  # a worker's SIGTERM before its loop runs: stop once it does
    if worker:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda signum, _frame: early.append(signum))
        secret = read_parent_secret()
    else:
        try:
            secret = load_secret(args)
        except ValueError as e:
            return _err(str(e))
        if not is_loopback(args.host) and secret is None:
            return _err(f"--host {args.host} is not loopback: anyone who can reach it could "
                        "stream poses and use the server; give every client a shared secret "
                        "with --secret-file FILE (or --secret)")
        if args.workers > 1 and not sys.platform.startswith("linux"):
            return _err("--workers > 1 needs Linux")
    _raise_fd_limit(2 * args.max_sessions + 2 + CLOSING_EXTRA + 64)
    if not worker:
        try:
            listener = bind_listener(args.host, args.port)
        except OSError as e:
            return _err(f"cannot listen on {args.host}:{args.port}: {e}")
        if args.workers > 1:
            if not Path(args.model).is_file():
                listener.close()
                return _err(f"cannot load model {args.model}: no such file")
            _secret_note(args, secret)
            return run_workers(args, listener, secret)
    else:
        listener = socket.socket(fileno=args.listen_fd)
        if args.handoff_fds:  # our inbox, then every worker's inbox by index
            fds = [int(f) for f in args.handoff_fds.split(",")]
            handoff = (socket.socket(fileno=fds[0]), [socket.socket(fileno=f) for f in fds[1:]])
    try:  # connections arriving meanwhile wait in the listen backlog
        factory = shared_model_factory(args.model, args.threads, args.convention,
                                       args.height, args.arm_span)
    except (OSError, ValueError) as e:
        listener.close()
        what = "fit the body" if args.height is not None and "model" not in str(e) else (
            f"load model {args.model}")
        return _err(f"cannot {what}: {e}")
    server = PoseServer(factory, args.host, args.port, max_sessions=args.max_sessions,
                        idle_timeout=args.idle_timeout,
                        handshake_timeout=args.handshake_timeout,
                        frame_timeout=args.frame_timeout, convention=args.convention,
                        secret=secret, listener=listener,
                        max_rate=args.max_rate or None, worker=args.worker_index,
                        handoff=handoff,
                        first_session_number=((args.worker_index or 0) << 24) + 1)
    host, port = server.start()
    if not worker:
        _secret_note(args, secret)
    body = (f", body {args.height:g} m" + (f" / arm span {args.arm_span:g} m"
                                           if args.arm_span else "")
            if args.height is not None else "")
    print(f"bpg serve: listening on {host}:{port} (wire v{wire.VERSION}, convention "
          f"{args.convention}, max sessions {args.max_sessions}, idle timeout "
          f"{args.idle_timeout:g} s" + (", shared secret" if secret else "") + body + ")",
          flush=True)
    if worker:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda signum, _frame: server.stop())
        if early:
            server.stop()
        stop_when_parent_goes(server.stop)
    serve_until_signal(server)
    if worker:
        print(WORKER_METRICS + json.dumps(server.metrics()), flush=True)
    return 0


def serve_until_signal(server: PoseServer) -> None:
    """Run the loop in this (main) thread until SIGINT or SIGTERM, then print the metrics."""

    def on_signal(signum: int, _frame: object) -> None:
        server.stop()

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        server.serve_forever()
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    print(server.report(), flush=True)
