"""`rigd serve` and the commands that talk to it (status, stop, estop, arm, clear-estop,
call; run without --sim/--port)."""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from rigd.config import ConfigError

EXIT_REFUSED = 1          # the daemon answered ok: false (or did not confirm a stop)
EXIT_RUN_FAILED = 3       # `rigd run` handed to the daemon: aborted, preempted, refused


def _connect(args):
    from rigd.service.servers import Client, SocketSecurityError, default_socket
    tcp = getattr(args, "tcp", None)
    path = Path(args.socket) if getattr(args, "socket", None) else default_socket()
    try:
        token = _client_token(args) if tcp is not None else None
        return Client(path, tcp=tcp, token=token)
    except SocketSecurityError as exc:
        raise ConfigError(str(exc)) from None
    except OSError as exc:
        where = f"127.0.0.1:{tcp}" if tcp is not None else str(path)
        raise ConfigError(f"{where}: no rigd daemon there ({exc.strerror or exc}); start `rigd serve`, "
                          "or give --sim or --port PATH to run in this process") from None


def _client_token(args) -> str:
    from rigd.service.servers import read_token_file
    if getattr(args, "token_file", None):
        return read_token_file(args.token_file)
    token = os.environ.get("RIGD_TOKEN")
    if not token:
        raise ConfigError("--tcp needs the daemon's token: --token-file FILE or RIGD_TOKEN")
    return token


def run_on_daemon(args) -> int:
    """No --sim or --port: hand the schedule to the running daemon. The daemon uses its own
    settings and model, so options that would change them here are refused; Ctrl-C stops the
    motor (the daemon's stop, on a fresh connection) rather than leave the job running."""
    local = [flag for flag, on in (("--set", args.overrides), ("--config", args.config), ("--model", args.model),
                                   ("--fault", args.fault), ("--fil", args.fil)) if on]
    if local:
        raise ConfigError(f"{', '.join(local)}: the daemon runs with its own settings and model; give them "
                          "to `rigd serve`, or run here with --sim or --port PATH")
    client = _connect(args)
    try:
        reply = client.call("run", schedule=Path(args.schedule).read_text())
    except KeyboardInterrupt:
        stopper = _connect(args)
        try:
            stop = stopper.call("stop")
        finally:
            stopper.close()
        print(f"rigd: interrupted: {stop.get('text') or stop.get('error')}", file=sys.stderr)
        return 130
    finally:
        client.close()
    if not reply.get("ok"):
        print(f"rigd: run failed: {reply.get('error')}", file=sys.stderr)
        return EXIT_RUN_FAILED
    print(json.dumps(reply["segments"], indent=2))
    return 0


def _add_client_args(q) -> None:
    q.add_argument("--socket", help="control socket (default: $XDG_RUNTIME_DIR/rigd.sock or /tmp/rigd-$UID/)")
    q.add_argument("--tcp", type=int, help="the daemon's TCP listener on 127.0.0.1 instead")
    q.add_argument("--token-file", help="with --tcp: the token (else $RIGD_TOKEN)")
    q.add_argument("--json", action="store_true", help="print the whole reply as JSON")


def add_daemon_parsers(sub) -> None:
    p = sub.add_parser("serve", help="the daemon: closed-loop control and the control socket")
    from rigd.service.cli import _add_target
    _add_target(p)
    p.add_argument("--model", help="identified motor model (rigd identify)")
    p.add_argument("--socket", help="Unix control socket (default $XDG_RUNTIME_DIR/rigd.sock, else "
                                    "/tmp/rigd-$UID/rigd.sock in a 0700 directory)")
    p.add_argument("--tcp", type=int, help="also listen on 127.0.0.1:PORT (needs a token)")
    p.add_argument("--token-file", help="the TCP token, in a file only you can read (else $RIGD_TOKEN, "
                                        "else a fresh one written next to the socket)")
    p.add_argument("--token", help="refused: a token in argv is visible to every user (use --token-file)")
    p.add_argument("--runs-dir", help="root of run folders (default ~/.local/share/rigd/runs)")
    p.add_argument("--no-record", action="store_true", help="no run folder")
    p.add_argument("--record-budget-mb", type=float, default=4096.0,
                   help="disk budget of the daemon's recording segments; the oldest go first (default 4096)")
    p.add_argument("--twin-preset", default="spiderwire-58in",
                   help="the lockstep twin: a preset, or 'none' (default: %(default)s, the rig's own line)")
    p.add_argument("--serve-port", type=int, default=9876, help="Rerun stream for viewers (loopback)")
    p.add_argument("--viewer", action="store_true", help="also start a Rerun viewer attached to it")
    p.add_argument("--job-wait", type=float, default=120.0,
                   help="a job not started within this many seconds is cancelled (default 120)")
    p.set_defaults(func=cmd_serve)
    for name, cmd, help_ in (("status", "status", "print the daemon's status"),
                             ("stop", "stop", "stop the motor (preempts); prints the rig's confirmation"),
                             ("estop", "estop", "latched e-stop (preempts); prints the rig's confirmation"),
                             ("arm", "arm", "re-arm after a trip (after an e-stop: clear-estop first)"),
                             ("clear-estop", "clear_estop", "clear a latched e-stop (then arm)")):
        q = sub.add_parser(name, help=help_)
        _add_client_args(q)
        q.set_defaults(func=cmd_client, client_cmd=cmd)
    q = sub.add_parser("call", help="send any control command to the daemon, e.g. "
                                    "`rigd call hold speed_rad_s=12 duration_s=5`")
    q.add_argument("command", help="status, arm, clear_estop, stop, estop, set_speed, ramp, settle, "
                                   "hold, mark, run")
    q.add_argument("fields", nargs="*", metavar="KEY=VALUE", help="values are JSON (else text)")
    _add_client_args(q)
    q.set_defaults(func=cmd_call)


def _default_socket():
    from rigd.service.servers import default_socket
    return default_socket()


def _server_token(args, socket_dir: Path) -> tuple[str, str]:
    """(token, where it came from)."""
    from rigd.service.servers import read_token_file, write_token_file
    if args.token_file:
        return read_token_file(args.token_file), args.token_file
    if os.environ.get("RIGD_TOKEN"):
        if len(os.environ["RIGD_TOKEN"]) < 16:
            raise ConfigError("RIGD_TOKEN: shorter than 16 characters")
        return os.environ["RIGD_TOKEN"], "$RIGD_TOKEN"
    path = socket_dir / "rigd.token"
    return write_token_file(path), str(path)


def default_config_file() -> Path | None:
    """The settings `rigd serve` reads when no --config is given: the XDG config dir's
    rigd/rigd.toml (~/.config/rigd/rigd.toml), else /etc/rigd/rigd.toml, else none."""
    xdg = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    for path in (Path(xdg) / "rigd" / "rigd.toml", Path("/etc/rigd/rigd.toml")):
        if path.is_file():
            return path
    return None


def cmd_serve(args) -> int:
    import signal
    import threading

    from rigd.service.cli import _loop_settings, _model, _open_record, _session, _twin_config
    from rigd.service.scheduler import RigService
    from rigd.service.servers import (SocketSecurityError, TcpControlServer, UnixControlServer,
                                      prepare_socket_path)
    if args.token:
        raise ConfigError("--token: a token on the command line is visible to every user of this machine "
                          "(ps, /proc/PID/cmdline); put it in a file only you can read (--token-file) or in "
                          "RIGD_TOKEN")
    if not args.sim and not args.port:
        raise ConfigError("give --sim or --port PATH (or --port auto)")
    if args.config is None and (found := default_config_file()) is not None:
        args.config = str(found)
        print(f"rigd serve: settings from {found}", file=sys.stderr, flush=True)
    if args.port == "auto":
        from rigd.link.ports import resolve
        args.port = resolve("auto")
    if args.sim and args.speedup == "max":
        args.speedup = "1"           # a daemon waits for people: real time unless told otherwise
    try:
        sock_path = prepare_socket_path(Path(args.socket) if args.socket else None)
        token = _server_token(args, sock_path.parent) if args.tcp is not None else None
    except SocketSecurityError as exc:
        raise ConfigError(str(exc)) from None
    model = _model(args)
    settings = _loop_settings(args, model)
    recorded, tlog = _open_record(args, "serve", {"name": "serve", "segment": "jobs sent over the control "
                                  "socket (see /rig/events)"}, settings, _twin_config(args))
    if recorded and recorded.folder.recovered:
        for f in recorded.folder.recovered:
            print(f"rigd serve: marked {f} interrupted (its process had died)", file=sys.stderr, flush=True)
    try:
        session = _session(args, tlog)
    except ConfigError:
        if recorded:
            recorded.close("could not open the rig")
        raise
    if recorded:
        recorded.link_summary = session.link.summary
    if recorded:
        recorded.budget_mb = args.record_budget_mb
    service = RigService(session, settings, recorded)
    service.job_wait_s = args.job_wait
    if recorded and recorded.recording.url:
        print(f"rigd serve: live view: rerun {recorded.recording.url}", file=sys.stderr, flush=True)
        if args.viewer:
            import subprocess
            subprocess.Popen(["rerun", recorded.recording.url])
    servers = []
    try:
        servers.append(UnixControlServer(sock_path, service))
        if args.tcp is not None:
            servers.append(TcpControlServer(args.tcp, service, token[0]))
    except (RuntimeError, OSError) as exc:
        for s in servers:
            s.server_close()
        session.close()
        if recorded:
            recorded.close(f"could not listen: {exc}")
        raise ConfigError(str(exc)) from None
    if args.tcp is not None:
        print(f"rigd serve: tcp 127.0.0.1:{args.tcp}, token from {token[1]}", file=sys.stderr, flush=True)
    for s in servers:
        threading.Thread(target=s.serve_forever, daemon=True).start()
    # the first signal ends a running job and stops the motor; a second makes it an e-stop
    signal.signal(signal.SIGTERM, lambda *_: service.shutdown())
    signal.signal(signal.SIGINT, lambda *_: service.shutdown())
    print(f"rigd serve: control socket {sock_path}", file=sys.stderr, flush=True)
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


def _print_reply(args, reply: dict) -> None:
    if args.json or args.client_cmd == "status":
        print(json.dumps(reply, indent=2))
    elif reply.get("ok"):
        print(reply.get("text") or "ok")
    else:
        print(f"rigd {args.client_cmd}: {reply.get('text') or reply.get('error')}", file=sys.stderr)


def cmd_client(args) -> int:
    client = _connect(args)
    try:
        reply = client.call(args.client_cmd)
    finally:
        client.close()
    _print_reply(args, reply)
    return 0 if reply.get("ok") else EXIT_REFUSED


def cmd_call(args) -> int:
    fields = {}
    for kv in args.fields:
        key, sep, value = kv.partition("=")
        if not sep:
            raise ConfigError(f"{kv}: expected KEY=VALUE")
        try:
            fields[key] = json.loads(value)
        except json.JSONDecodeError:
            fields[key] = value
    if args.command == "run" and "schedule" in fields and Path(str(fields["schedule"])).is_file():
        fields["schedule"] = Path(fields["schedule"]).read_text()
    client = _connect(args)
    try:
        reply = client.call(args.command, **fields)
    finally:
        client.close()
    args.client_cmd = args.command
    _print_reply(args, reply) if args.command != "status" else print(json.dumps(reply, indent=2))
    if reply.get("ok") and not args.json and "segments" in reply:
        print(json.dumps(reply["segments"], indent=2))
    return 0 if reply.get("ok") else EXIT_REFUSED
