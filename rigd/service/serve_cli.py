"""`rigd serve` and the commands that talk to it (status, stop, estop; run without --sim/--port)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from rigd.config import ConfigError
from rigd.service.cli import _add_target, _loop_settings, _model, _open_record, _session, _twin_config


def run_on_daemon(args) -> int:
    """No --sim or --port: hand the schedule to the running daemon."""
    from rigd.service.daemon import DEFAULT_SOCKET, Client
    try:
        client = Client(DEFAULT_SOCKET)
    except OSError:
        raise ConfigError(f"no rigd daemon at {DEFAULT_SOCKET}: start `rigd serve`, or give --sim "
                          "or --port PATH to run in this process") from None
    try:
        reply = client.call("run", schedule=Path(args.schedule).read_text())
    finally:
        client.close()
    if not reply.get("ok"):
        print(f"rigd: run failed: {reply.get('error')}", file=sys.stderr)
        return 3
    print(json.dumps(reply["segments"], indent=2))
    return 0


def add_daemon_parsers(sub) -> None:
    p = sub.add_parser("serve", help="the daemon: closed-loop control and the control socket")
    _add_target(p)
    p.add_argument("--model", help="identified motor model (rigd identify)")
    p.add_argument("--socket", help=f"Unix control socket (default {_default_socket()})")
    p.add_argument("--tcp", type=int, help="also listen on 127.0.0.1:PORT (needs --token or prints one)")
    p.add_argument("--token", help="token required on the TCP listener")
    p.add_argument("--runs-dir", help="root of run folders (default ~/.local/share/rigd/runs)")
    p.add_argument("--no-record", action="store_true", help="no run folder")
    p.add_argument("--twin-preset", default="russell-anderson-1977", help="the lockstep twin (or 'none')")
    p.add_argument("--serve-port", type=int, default=9876, help="Rerun stream for viewers (loopback)")
    p.add_argument("--viewer", action="store_true", help="also start a Rerun viewer attached to it")
    p.set_defaults(func=cmd_serve)
    for name, help_ in (("status", "print the daemon's status"), ("stop", "stop the motor (preempts)"),
                        ("estop", "latched e-stop (preempts)")):
        q = sub.add_parser(name, help=help_)
        q.add_argument("--socket", help="control socket")
        q.add_argument("--json", action="store_true")
        q.set_defaults(func=cmd_client, client_cmd=name)


def _default_socket():
    from rigd.service.daemon import DEFAULT_SOCKET
    return DEFAULT_SOCKET


def cmd_serve(args) -> int:
    import signal
    import threading

    from rigd.service.daemon import RigService, TcpControlServer, UnixControlServer
    if not args.sim and not args.port:
        raise ConfigError("give --sim or --port PATH")
    if args.sim and args.speedup == "max":
        args.speedup = "1"           # a daemon waits for people: real time unless told otherwise
    model = _model(args)
    settings = _loop_settings(args, model)
    recorded, tlog = _open_record(args, "serve", {"name": "serve", "segment": "jobs sent over the control "
                                  "socket (see /rig/events)"}, settings, _twin_config(args))
    session = _session(args, tlog)
    if recorded:
        recorded.link_summary = session.link.summary
    service = RigService(session, settings, recorded)
    if recorded and recorded.recording.url:
        print(f"rigd serve: live view: rerun {recorded.recording.url}", file=sys.stderr, flush=True)
        if args.viewer:
            import subprocess
            subprocess.Popen(["rerun", recorded.recording.url])
    try:
        unix = UnixControlServer(Path(args.socket) if args.socket else _default_socket(), service)
    except RuntimeError as exc:
        session.close()
        raise ConfigError(str(exc)) from None
    servers = [unix]
    if args.tcp:
        tcp = TcpControlServer(args.tcp, service, args.token)
        servers.append(tcp)
        print(f"rigd serve: tcp 127.0.0.1:{args.tcp} token {tcp.token}", file=sys.stderr, flush=True)
    for s in servers:
        threading.Thread(target=s.serve_forever, daemon=True).start()
    signal.signal(signal.SIGTERM, lambda *_: service.shutdown())
    signal.signal(signal.SIGINT, lambda *_: service.shutdown())
    print(f"rigd serve: control socket {unix.path}", file=sys.stderr, flush=True)
    try:
        service.run()
    finally:
        for s in servers:
            s.shutdown()
            s.server_close()
        if recorded:
            recorded.link_stats(service.loop.time_s, session.link.summary())
            recorded.close(service.last_trip or "completed", firmware_version=session.link.firmware_version)
        session.close()
    return 0



def cmd_client(args) -> int:
    from rigd.service.daemon import Client
    path = Path(args.socket) if args.socket else _default_socket()
    try:
        client = Client(path)
    except OSError as exc:
        raise ConfigError(f"{path}: no rigd daemon there ({exc.strerror}); start `rigd serve`") from None
    try:
        reply = client.call(args.client_cmd)
    finally:
        client.close()
    if args.json or args.client_cmd == "status":
        print(json.dumps(reply, indent=2))
    return 0 if reply.get("ok") else 1
