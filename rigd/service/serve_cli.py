"""`rigd serve` and the commands that talk to it (status, stop, estop, arm, clear-estop,
call; run without --sim/--port)."""
from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

from rigd.config import ConfigError
from rigd.service.ending import EXIT_SIGNAL, EXIT_STOP_UNCONFIRMED
from rigd.service.protocol import URGENT_WAIT_S
from rigd.service.status_text import speed_words as _speed, status_lines

EXIT_REFUSED = 1          # the daemon answered ok: false (or did not confirm a stop)
EXIT_RUN_FAILED = 3       # `rigd run` handed to the daemon: it ran and was aborted or preempted (refused: 1)


def _connect(args, timeout: float | None = None):
    from rigd.service.servers import Client, SocketSecurityError, default_socket
    tcp = getattr(args, "tcp", None)
    path = Path(args.socket) if getattr(args, "socket", None) else default_socket()
    try:
        token = _client_token(args) if tcp is not None else None
        return Client(path, tcp=tcp, token=token, timeout=timeout)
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


def run_on_daemon(args, start=None, shapes: bool = False) -> int:
    """No --sim or --port: hand the schedule to the running daemon. The daemon uses its own
    settings and model, so options that would change them here are refused; Ctrl-C stops the
    motor (the daemon's stop, on a fresh connection) rather than leave the job running.
    `shapes`: the schedule has shape segments, which the daemon plans on its own twin (said
    before it runs, since this side's --twin-preset is then not used), and whose results are
    printed after it as a standalone run prints them."""
    local = [flag for flag, on in (("--set", args.overrides), ("--config", args.config), ("--model", args.model),
                                   ("--fault", args.fault), ("--fil", args.fil),
                                   ("--twin-accurate", args.twin_accurate)) if on]
    if local:
        raise ConfigError(f"{', '.join(local)}: the daemon runs with its own settings and model; give them "
                          "to `rigd serve`, or run here with --sim or --port PATH")
    from rigd.schedule.model import ScheduleError, read_schedule_text
    try:
        text = read_schedule_text(args.schedule)     # the daemon's request limit follows its size
    except ScheduleError as exc:
        raise ConfigError(str(exc)) from None
    from rigd.service.lines import RunProgress, lead_in_text, say
    if shapes:
        say(_daemon_twin_words(args))
    client = _connect(args)
    got: list[int] = []
    shown = RunProgress()

    said = []

    def progress(event: dict) -> None:            # as standalone: a line as each segment ends
        if start and not said and event.get("event") in ("start", "lead_in"):
            said.append(True)
            say(f"rigd: resuming {start.words}")       # once it runs, not before a refusal
        if args.json:
            return
        if event.get("event") == "start":
            shown.start(event.get("of"))
        elif event.get("event") == "segment":
            shown.segment(event.get("stats") or {})
        elif event.get("event") == "pause":
            say(f"rigd: {event.get('text')}: `rigd resume` goes on")
        elif event.get("event") == "lead_in":
            say(lead_in_text(event.get("stats") or {}, start.segment if start else "?"))

    def interrupt(signum, frame):
        got.append(signum)
        if len(got) == 1:
            raise KeyboardInterrupt            # the first: end the wait, stop the motor
        # later ones never cancel that stop: they make it an e-stop (sent once it is out)
    # installed explicitly, and kept until the stop is answered: a job started in the
    # background of a script inherits SIGINT ignored; SIGTERM or a closed terminal must stop
    # the motor too, and a second Ctrl-C must not kill the client before its stop is sent
    old = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        try:
            fields = {"from_segment": start.segment} if start else {}
            reply = client.call("run", schedule=text, on_progress=progress, **fields)
        except (ConnectionError, OSError) as exc:  # the daemon died mid-job: nobody confirms a stop
            print(f"rigd: run: {_no_answer('stop', exc)['error']}", file=sys.stderr)
            return EXIT_STOP_UNCONFIRMED
        except KeyboardInterrupt:
            return _stop_after_signal(args, got, client)
    finally:
        shown.close()
        if not got:                                # after a signal ours stay: a late second one
            for sig, handler in old.items():       # must not kill the client as it exits
                signal.signal(sig, handler)
        client.close()
    if args.json:
        print(json.dumps(reply, indent=2))
    else:
        for seg in (reply.get("segments") or [])[shown.shown:]:   # any the lines missed
            shown.segment(seg)
        shown.close()
        from rigd.record.shape_results import cut_line, result_lines
        for line in result_lines(reply.get("segments") or []) + [x for x in [cut_line(reply.get("cut_segment"))] if x]:
            print(line)
    if not reply.get("ok"):
        print(f"rigd: run failed: {reply.get('error')}", file=sys.stderr)
        cut = reply.get("cut_segment")
        if cut:                                    # what to resume from (the run folder says so too)
            print(f"rigd: it cut segment {cut['segment']} ({cut['kind']}, index {cut['index']}); "
                  f"{cut['index']} of {cut['of']} segments finished before it", file=sys.stderr)
        if reply.get("stop_confirmed") is False:
            return EXIT_STOP_UNCONFIRMED
        # refused or cancelled before it started (no status: nothing ran) is a refusal
        return EXIT_RUN_FAILED if reply.get("status") else EXIT_REFUSED
    late = reply.get("tick_lateness") or {}
    if late.get("ticks_over_warn"):                # the daemon's warnings went to its journal
        print(f"rigd: warning: the daemon's host was late: {late['ticks_over_warn']} ticks over "
              f"{late.get('warn_ms')} ms, the worst {late.get('max_ms')} ms", file=sys.stderr)
    if not args.json:
        n = len(reply.get("segments") or [])
        held = "" if reply.get("stopped") or not reply.get("text") else f"; {reply['text']}"
        print(f"rigd: run completed on the daemon: {n} segment{'s' if n != 1 else ''}"
              + (f"; {reply['stopped']}" if reply.get("stopped") else "") + held, file=sys.stderr)
    return 0


def _daemon_twin_words(args) -> str:
    """Which twin the daemon plans a job's shape segments on (its status), against this side's
    --twin-preset, which a daemon's job does not use."""
    try:
        st = _call(args, "status", timeout=STATUS_WAIT_S)
    except ConfigError:
        st = {}
    preset = (st.get("twin") or {}).get("preset") if st.get("ok") else None
    mine = args.twin_preset if args.twin_preset_given else None     # the default is no choice to overrule
    other = "" if preset == mine or mine is None else f"; this side's --twin-preset {mine} is not used"
    return (f"rigd: the daemon plans the shape segments on its own twin ({preset or 'none it reported'}){other}")


def daemon_runs_dir(args) -> str | None:
    """The root the daemon records its sessions under (its status' run_folder), where `rigd
    run --resume NAME` handed to it looks; None when it records nothing or does not answer."""
    try:
        st = _call(args, "status", timeout=STATUS_WAIT_S)
    except ConfigError:
        return None
    folder = st.get("run_folder") if st.get("ok") else None
    return str(Path(folder).parent) if folder else None


def _stop_after_signal(args, got: list[int], client=None) -> int:
    """A signal ended `rigd run` handed to the daemon: stop the motor there (an e-stop if a
    second signal came meanwhile), and exit as the daemon's answer says; the job's reply, if
    it comes on `client` soon after, gives the shape segments' lines (a CUT one too)."""
    stop = _call(args, "stop", timeout=URGENT_WAIT_S)
    name = signal.Signals(got[0]).name
    said = f"rigd: interrupted by {name}: {stop.get('text') or stop.get('error')}"
    if len(got) > 1:
        estop = _call(args, "estop", timeout=URGENT_WAIT_S)
        said += f"; e-stop by a second signal: {estop.get('text') or estop.get('error')}"
        stop = stop if not estop.get("ok") else estop
    print(said, file=sys.stderr)
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)        # said and done: a late one must not cut the exit
    reply = client.reply_within(STATUS_WAIT_S) if client is not None and not args.json else None
    if reply:                                     # the job ends as the stop preempts it
        from rigd.record.shape_results import cut_line, result_lines
        for line in result_lines(reply.get("segments") or []) + [x for x in [cut_line(reply.get("cut_segment"))] if x]:
            print(line)
    if not stop.get("ok"):
        return EXIT_STOP_UNCONFIRMED
    return EXIT_SIGNAL.get(got[0], 130)


# how long a client waits for the daemon: a stop is answered within the daemon's own bound
# (RigService.urgent_wait_s, 10 s) plus its confirmation (protocol.URGENT_WAIT_S); status at once
STATUS_WAIT_S = 10.0
STOPPING = ("stop", "estop")


def _no_answer(cmd: str, exc: BaseException) -> dict:
    """The reply a client makes up when the daemon does not answer: for a stop, that it is
    NOT confirmed (the motor's state is unknown)."""
    why = ("did not answer in time (is it frozen?)" if isinstance(exc, TimeoutError)
           else "closed the connection (did it die?)")
    if cmd in STOPPING:
        text = f"{'e-stop' if cmd == 'estop' else 'stop'} NOT confirmed: the daemon {why}; cut power"
        return {"ok": False, "confirmed": False, "stop_confirmed": False, "error": text, "text": text}
    return {"ok": False, "error": f"{cmd.replace('_', '-')}: the daemon {why}"}


SOCKET_HELP = "the daemon's Unix control socket (default: $XDG_RUNTIME_DIR/rigd.sock, else /tmp/rigd-$UID/rigd.sock)"


def _add_client_args(q, json_help: str = "print the daemon's whole reply as JSON") -> None:
    q.add_argument("--socket", metavar="PATH", help=SOCKET_HELP)
    q.add_argument("--tcp", type=int, metavar="PORT", help="the daemon's TCP listener on 127.0.0.1:PORT instead")
    q.add_argument("--token-file", metavar="FILE", help="with --tcp: the token (else $RIGD_TOKEN)")
    q.add_argument("--json", action="store_true", help=json_help)


def add_daemon_parsers(sub) -> None:
    p = sub.add_parser("serve", help="the daemon: closed-loop control and the control socket")
    from rigd.service.target import add_target_options
    add_target_options(p)
    p.set_defaults(speedup="1")
    for action in p._actions:
        if action.dest == "speedup":
            action.help = ("with --sim: N times real time (max does not apply: a daemon keeps its clients' "
                           "time)")
    p.add_argument("--model", help="identified motor model (rigd identify)")
    p.add_argument("--socket", metavar="PATH", help="Unix control socket (default $XDG_RUNTIME_DIR/rigd.sock, "
                                    "else /tmp/rigd-$UID/rigd.sock in a 0700 directory)")
    p.add_argument("--tcp", type=int, metavar="PORT", help="also listen on 127.0.0.1:PORT (needs a token)")
    p.add_argument("--token-file", metavar="FILE", help="the TCP token, in a file only you can read (else "
                                        "$RIGD_TOKEN, else a fresh one written next to the socket)")
    p.add_argument("--token", help="refused: a token in argv is visible to every user (use --token-file)")
    from rigd.web import DEFAULT_PORT
    p.add_argument("--web", nargs="?", type=int, const=DEFAULT_PORT, metavar="PORT",
                   help=f"also serve the web page on 127.0.0.1:PORT (default port {DEFAULT_PORT}; 0: any free "
                        "one); it prints the URL with the token (the --tcp token)")
    p.add_argument("--web-bind", default="127.0.0.1", metavar="ADDR",
                   help="the page's address (another than loopback opens it to the network: warned)")
    p.add_argument("--runs-dir", help="root of run folders (default ~/.local/share/rigd/runs)")
    p.add_argument("--no-record", action="store_true", help="no run folder")
    p.add_argument("--record-budget-mb", type=float, default=4096.0, metavar="MB",
                   help="disk budget of the daemon's recording segments, MB; the oldest go first")
    p.add_argument("--twin-preset", default="spiderwire-58in",
                   help="the lockstep twin: a preset, or 'none' (default: %(default)s, the rig's own line)")
    from rigd.service.target import TWIN_ACCURATE_HELP
    p.add_argument("--twin-accurate", action="store_true", help=TWIN_ACCURATE_HELP)
    p.add_argument("--serve-port", type=int, default=9876, metavar="PORT",
                   help="TCP port of the Rerun stream for viewers")
    p.add_argument("--viewer", action="store_true", help="also start a Rerun viewer attached to it")
    p.add_argument("--job-wait", type=float, default=120.0, metavar="S",
                   help="a job not started within this many seconds is cancelled, s")
    from rigd.service.target import add_camera_options
    add_camera_options(p)
    p.set_defaults(func=cmd_serve)
    for name, cmd, help_ in (("status", "status", "the daemon's state: rig, speed, trip, job, twin, link"),
                             ("stop", "stop", "stop the motor (preempts); prints the rig's confirmation"),
                             ("estop", "estop", "latched e-stop (preempts); prints the rig's confirmation"),
                             ("arm", "arm", "re-arm after a trip (after an e-stop: clear-estop first)"),
                             ("clear-estop", "clear_estop", "clear a latched e-stop (then arm)"),
                             ("resume", "resume", "resume a schedule waiting at an operator pause")):
        q = sub.add_parser(name, help=help_, description=help_)
        _add_client_args(q, "print the daemon's whole reply as JSON" if cmd != "status" else
                         "the daemon's status reply as JSON (speeds rad/s, times s)")
        if cmd == "status":
            q.add_argument("--watch", action="store_true", help="a live view, redrawn every --interval s "
                           "(speed and setpoint traced); Ctrl-C ends it")
            q.add_argument("--interval", type=float, default=0.5, help="--watch: seconds between redraws "
                           "(default: %(default)s)")
            q.add_argument("--count", type=int, help="--watch: stop after this many redraws")
        if cmd == "clear_estop":
            q.add_argument("--port", metavar="PATH", help="no daemon: clear the rig's e-stop on this serial "
                           "port directly, and the host's latch for it (after `rigd run --port`)")
        q.set_defaults(func=cmd_status if cmd == "status" else cmd_client, client_cmd=cmd)
    q = sub.add_parser("set-speed", help="hold the motor at a speed until `rigd stop` (or for --duration)",
                       description="Hold the motor at SPEED (rad/s, or rpm with --rpm) through the daemon: "
                                   "until `rigd stop` or the next job, or for --duration seconds and then stop.")
    q.add_argument("speed", type=float, metavar="SPEED", help="the speed, rad/s (rpm with --rpm)")
    q.add_argument("--rpm", action="store_true", help="SPEED is in revolutions per minute")
    q.add_argument("--duration", type=float, metavar="S",
                   help="hold this many seconds, then stop the motor (default: hold until `rigd stop`)")
    _add_client_args(q)
    q.set_defaults(func=cmd_set_speed, client_cmd="set_speed")
    q = sub.add_parser("call", help="send any control command to the daemon, e.g. "
                                    "`rigd call hold speed_rad_s=12 duration_s=5`")
    q.add_argument("command", help="status, arm, clear_estop, stop, estop, set_speed, ramp, settle, "
                                   "hold, mark, run (fields in SI: rad/s, s)")
    q.add_argument("fields", nargs="*", metavar="KEY=VALUE", help="values are JSON (else text)")
    _add_client_args(q)
    q.set_defaults(func=cmd_call)


def _default_socket():
    from rigd.service.servers import default_socket
    return default_socket()


def _server_token(args, socket_dir: Path) -> tuple[str, str, Path | None]:
    """(token, where it came from, the file to write it to once the listeners are ours, or
    None). Reads only: a daemon refused for a busy port must not rewrite the running one's."""
    import secrets

    from rigd.service.servers import read_token_file
    if args.token_file:
        return read_token_file(args.token_file), args.token_file, None
    if os.environ.get("RIGD_TOKEN"):
        if len(os.environ["RIGD_TOKEN"]) < 16:
            raise ConfigError("RIGD_TOKEN: shorter than 16 characters")
        return os.environ["RIGD_TOKEN"], "$RIGD_TOKEN", None
    path = socket_dir / "rigd.token"
    return secrets.token_urlsafe(32), str(path), path


def _listen(sock_path: Path, tcp: int | None, token, web: tuple[str, int] | None = None) -> list:
    """The control listeners, bound before the daemon does anything else: the bind is what
    refuses a second daemon (its socket, its port), so a refused one has written no token,
    made no run folder and not opened the rig (opening an Arduino's port resets it). Their
    service is attached once it exists; they serve nothing before. `web`: (address, port)
    of the page (rigd.web)."""
    from rigd.service.servers import TcpControlServer, UnixControlServer
    servers, where = [], f"127.0.0.1:{tcp}"
    try:
        if tcp is not None:                     # first: a busy port leaves no socket file behind
            servers.append(TcpControlServer(tcp, None, token[0]))
        if web is not None:
            from rigd.web.server import WebServer
            where = f"{web[0]}:{web[1]}"
            servers.append(WebServer(web[1], token[0], web[0]))
        where = str(sock_path)
        servers.append(UnixControlServer(sock_path, None))
    except (RuntimeError, OSError) as exc:
        for s in servers:
            s.server_close()
        raise ConfigError(f"{where}: {exc.strerror}" if getattr(exc, "strerror", None) else str(exc)) from None
    return servers


def default_config_file() -> Path | None:
    """The settings `rigd serve` reads when no --config is given: the XDG config dir's
    rigd/rigd.toml (~/.config/rigd/rigd.toml), else /etc/rigd/rigd.toml, else none."""
    xdg = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    for path in (Path(xdg) / "rigd" / "rigd.toml", Path("/etc/rigd/rigd.toml")):
        if path.is_file():
            return path
    return None


def cmd_serve(args) -> int:
    from rigd.service.servers import SocketSecurityError, prepare_socket_path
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
        raise ConfigError("--speedup max: a daemon runs on its clients' clock (jobs, holds, status), so it "
                          "cannot run as fast as the CPU allows; give a number (1 = real time, the default)")
    if not args.sim and args.speedup not in ("1", "max"):
        raise ConfigError(f"--speedup {args.speedup}: only with --sim (a real rig runs in real time)")
    from rigd.record.rerun_viewer import viewer_binary
    viewer = viewer_binary() if args.viewer else None
    if args.viewer and (args.no_record or viewer is None):
        raise ConfigError("--viewer: " + ("--no-record has no stream to view" if args.no_record else
                          "no Rerun viewer (`rerun`) on PATH; pip install rerun-sdk, or leave out --viewer "
                          "and attach one later with the `rerun URL` this prints"))
    if args.web is not None and not 0 <= args.web <= 65535:
        raise ConfigError(f"--web {args.web}: a TCP port, 1 to 65535 (0: any free one)")
    try:
        sock_path = prepare_socket_path(Path(args.socket) if args.socket else None)
        token = _server_token(args, sock_path.parent) if args.tcp is not None or args.web is not None else None
    except SocketSecurityError as exc:
        raise ConfigError(str(exc)) from None
    if args.web is not None:
        from rigd.web.server import bind_warning
        if (warning := bind_warning(args.web_bind)):
            print(f"rigd serve: warning: {warning}", file=sys.stderr, flush=True)
    servers = _listen(sock_path, args.tcp, token, (args.web_bind, args.web) if args.web is not None else None)
    try:
        return _serve(args, sock_path, servers, token, viewer)
    except BaseException:
        for s in servers:
            s.server_close()
        raise


def _serve(args, sock_path: Path, servers: list, token, viewer) -> int:
    """`rigd serve` once its listeners are bound (see _listen)."""
    import threading

    from rigd.service.target import (camera_plan, loop_settings, motor_model, open_record, session_with_cameras,
                                     twin_config)
    from rigd.service.scheduler import RigService
    from rigd.service.servers import write_token_file
    if token is not None and token[2] is not None:
        write_token_file(token[2], token[0])
    model = motor_model(args)
    settings = loop_settings(args, model)
    cameras, tether = camera_plan(args)
    try:
        recorded, tlog = open_record(args, "serve", {"name": "serve", "segment": "jobs sent over the control "
                                      "socket (see /rig/events)"}, settings, twin_config(args),
                                      [c.name for c in cameras])
    except BaseException:
        for c in cameras:
            c.close()
        raise
    if recorded and recorded.folder.recovered:
        for f in recorded.folder.recovered:
            print(f"rigd serve: marked {f} interrupted (its process had died)", file=sys.stderr, flush=True)
    try:
        session = session_with_cameras(args, tlog, tether, recorded, settings, cameras)
    except ConfigError as exc:
        if recorded:
            recorded.close(f"could not start: {exc}")
        raise
    if recorded:
        recorded.link_summary = session.link.summary
    if recorded:
        recorded.budget_mb = args.record_budget_mb
    twin_preset = None if args.twin_preset == "none" else (         # status's and the jobs' word for it
        args.twin_preset + (" (accurate)" if args.twin_accurate else ""))
    from rigd.service.estop_latch import HostEstopLatch
    latch = HostEstopLatch.for_port(args.port) if args.port else None     # --sim: a new rig each time
    service = RigService(session, settings, recorded, twin_preset=twin_preset, latch=latch)
    service.job_wait_s = args.job_wait
    if recorded and recorded.recording.url:
        print(f"rigd serve: live view: rerun {recorded.recording.url}", file=sys.stderr, flush=True)
        if args.viewer:
            import subprocess
            # loopback, and a free port: rerun's viewer binds 0.0.0.0:9876 unless told
            subprocess.Popen([viewer, "--bind", "127.0.0.1", "--port", "auto", recorded.recording.url])
    if args.tcp is not None:
        print(f"rigd serve: tcp 127.0.0.1:{args.tcp}, token from {token[1]}", file=sys.stderr, flush=True)
    from rigd.web.server import WebServer
    for s in servers:
        if isinstance(s, WebServer):              # the page: the same service, where it records
            s.attach(service, recorded.folder.path.parent if recorded else None,
                     recorded.recording.url if recorded else None)
            print(f"rigd serve: web page {s.url} (token from {token[1]})", file=sys.stderr, flush=True)
        s.service = service
        threading.Thread(target=s.serve_forever, daemon=True).start()
    # the first signal ends a running job and stops the motor; a second makes it an e-stop.
    # SIGHUP too: a closed terminal must not kill the daemon with the motor running
    def on_signal(signum, frame):
        if signum == signal.SIGHUP:               # cut short: the run says so (exit 129)
            service.shutdown("SIGHUP: the terminal closed", signum=signum)
        else:                                     # SIGTERM, SIGINT: the service's own stop (exit 0)
            service.shutdown(signal.Signals(signum).name)
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, on_signal)
    print(f"rigd serve: control socket {sock_path}", file=sys.stderr, flush=True)
    try:
        service.run()
    finally:
        if args.sim:
            from rigd.service.pace import report
            report(session, args.speedup, "rigd serve")
        for s in servers:
            s.shutdown()
            s.server_close()
        if recorded:
            recorded.link_stats(service.loop.time_s, session.link.summary())
            ending = service.ending
            recorded.close(ending.ended if ending else "the daemon failed before it stopped the motor",
                           firmware_version=session.link.firmware_version,
                           **(ending.fields() if ending else {"status": "aborted", "stop_confirmed": None}))
        if service.escalate_after_close() and recorded:   # a second signal while it closed
            recorded.folder.update(ended=service.ending.ended, **service.ending.fields())
        if recorded and recorded.folder.final_error:
            print(f"rigd serve: {recorded.folder.final_error}", file=sys.stderr, flush=True)
        session.close()
    ending = service.ending
    if ending is None:
        return 1
    print(f"rigd serve: {ending.line}", file=sys.stderr, flush=True)
    return ending.exit_code


def _print_reply(args, reply: dict) -> None:
    if args.json:
        print(json.dumps(reply, indent=2))
    elif reply.get("ok"):
        print(reply.get("text") or _did(args.client_cmd, reply))
    else:
        print(f"rigd {args.client_cmd.replace('_', '-')}: {reply.get('text') or reply.get('error')}",
              file=sys.stderr)


def _did(cmd: str, reply: dict) -> str:
    """One line for an ok reply without its own text."""
    if cmd == "set_speed":
        return f"holding {_speed(reply.get('setpoint_rad_s'))} until `rigd stop` or the next job"
    if cmd in ("hold", "ramp", "settle", "run"):
        segs = reply.get("segments") or []
        tail = f"; holding {_speed(reply['holding_rad_s'])}" if reply.get("holding_rad_s") else ""
        if reply.get("stopped"):
            tail = f"; {reply['stopped']}"
        return f"{cmd}: {len(segs)} segment{'s' if len(segs) != 1 else ''} done{tail}"
    if cmd == "mark":
        return "mark recorded"
    return f"{cmd}: ok"


def _call(args, cmd: str, timeout: float | None = None, **fields) -> dict:
    """One request; a daemon that does not answer within `timeout` (or dies) is a reply that
    says so (_no_answer), never a hang."""
    client = _connect(args, timeout)
    try:
        return client.call(cmd, **fields)
    except (ConnectionError, OSError) as exc:      # TimeoutError is an OSError
        return _no_answer(cmd, exc)
    finally:
        client.close()


def _exit_code(cmd: str, reply: dict) -> int:
    if reply.get("ok"):
        return 0
    if reply.get("stop_confirmed") is False or (cmd in STOPPING and reply.get("confirmed") is False):
        return EXIT_STOP_UNCONFIRMED               # the motor may still turn: cut power
    return EXIT_REFUSED


def _clear_estop_on_port(port: str) -> dict:
    """clear-estop with no daemon: the rig's (confirmed), then the host's latch for the port."""
    from rigd.control.loop import ControlLoop, LoopSettings, RunAborted
    from rigd.link.link import LinkError
    from rigd.service.estop_latch import HostEstopLatch
    from rigd.service.runner import PortSession
    from rigd.sim_command import sim_motor_model
    try:
        session = PortSession(port)
    except (LinkError, OSError, ValueError) as exc:
        raise ConfigError(f"--port {port}: cannot open it: {exc}") from None
    try:
        loop = ControlLoop(session, LoopSettings(model=sim_motor_model()))   # no motion: any model
        try:
            loop.wait_telemetry()
        except RunAborted as exc:
            return {"ok": False, "error": f"clear_estop: {exc}"}
        conf = loop.clear_estop()
    finally:
        session.close()
    if not conf.confirmed:
        return {"ok": False, "confirmed": False, "error": conf.text, "text": conf.text}
    unremoved = HostEstopLatch.for_port(port).clear()
    if unremoved:
        return {"ok": False, "confirmed": True, "error": unremoved}
    return {"ok": True, "confirmed": True, "text": f"{conf.text}; the host's latch cleared; now arm (a run arms itself)"}


def cmd_client(args) -> int:
    if getattr(args, "port", None):
        reply = _clear_estop_on_port(args.port)
        _print_reply(args, reply)
        return 0 if reply.get("ok") else EXIT_REFUSED
    urgent = args.client_cmd in ("stop", "estop", "arm", "clear_estop")
    reply = _call(args, args.client_cmd, timeout=URGENT_WAIT_S if urgent else STATUS_WAIT_S)
    _print_reply(args, reply)
    return _exit_code(args.client_cmd, reply)


def cmd_status(args) -> int:
    if args.watch:
        if args.json:
            raise ConfigError("--watch and --json: give one (--json is one reply; poll it for a stream)")
        if not 0.05 <= args.interval <= 3600:
            raise ConfigError(f"--interval {args.interval:g}: between 0.05 and 3600 s")
        if args.count is not None and args.count < 1:
            raise ConfigError(f"--count {args.count}: at least 1")
        from rigd.service.watch_cli import watch

        # a frozen daemon is shown within a redraw or two, not after the 10 s status wait
        wait_s = min(STATUS_WAIT_S, max(1.0, 2 * args.interval))

        def poll() -> dict:                       # a daemon gone (restarting) is shown, not fatal
            try:
                return _call(args, "status", timeout=wait_s)
            except ConfigError as exc:
                return {"ok": False, "error": str(exc)}
        return watch(poll, args.interval, args.count)
    elif args.interval != 0.5 or args.count is not None:
        raise ConfigError("--interval and --count go with --watch")
    reply = _call(args, "status", timeout=STATUS_WAIT_S)
    if args.json:
        print(json.dumps(reply, indent=2))
    elif not reply.get("ok"):
        print(f"rigd status: {reply.get('error')}", file=sys.stderr)
    else:
        print("\n".join(status_lines(reply)))
    return 0 if reply.get("ok") else EXIT_REFUSED


def cmd_set_speed(args) -> int:
    import math
    rad_s = args.speed * 2 * math.pi / 60 if args.rpm else args.speed
    if not math.isfinite(rad_s) or rad_s < 0:
        raise ConfigError(f"set-speed {args.speed:g}: a speed is a finite number >= 0")
    if args.duration is None:
        reply = _call(args, "set_speed", rad_s=rad_s)
        _print_reply(args, reply)
        return 0 if reply.get("ok") else EXIT_REFUSED
    if not math.isfinite(args.duration) or args.duration <= 0:
        raise ConfigError(f"--duration {args.duration:g}: seconds, > 0")
    client = _connect(args)
    try:
        reply = client.call("hold", speed_rad_s=rad_s, duration_s=args.duration)
    except KeyboardInterrupt:
        stop = _call(args, "stop", timeout=URGENT_WAIT_S)
        print(f"rigd set-speed: interrupted: {stop.get('text') or stop.get('error')}", file=sys.stderr)
        return 130
    finally:
        client.close()
    stop = None
    if reply.get("ok") and reply.get("holding_rad_s"):      # the daemon would keep it spinning
        stop = _call(args, "stop", timeout=URGENT_WAIT_S)
        reply["stop"] = stop
    if args.json:
        print(json.dumps(reply, indent=2))
    elif not reply.get("ok"):
        print(f"rigd set-speed: {reply.get('error')}", file=sys.stderr)
    else:
        seg = (reply.get("segments") or [{}])[-1]
        mean, settle = seg.get("mean_rad_s"), seg.get("settle_s")
        # the hold's mean is over the part after it settled; one that never settled averages
        # the whole hold, the slew from the last speed included: say which it is
        if not isinstance(mean, (int, float)):
            mean_text = ""
        elif isinstance(settle, (int, float)):
            mean_text = f": settled in {settle:.2f} s, then mean {_speed(mean)}"
        else:
            mean_text = (f": not settled in {args.duration:g} s (still slewing), so no settled mean; mean "
                         f"{_speed(mean)} over the whole hold, the slew included (a longer --duration settles)")
        end = (stop.get("text") or stop.get("error")) if stop else reply.get("stopped") or "motor stopped"
        print(f"held {_speed(rad_s)} for {args.duration:g} s{mean_text}; {end}")
    ok = reply.get("ok") and (stop is None or stop.get("ok"))
    return 0 if ok else EXIT_REFUSED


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
    if args.command == "status" and reply.get("ok") and not args.json:
        print("\n".join(status_lines(reply)))
    else:
        _print_reply(args, reply)
    return 0 if reply.get("ok") else EXIT_REFUSED
