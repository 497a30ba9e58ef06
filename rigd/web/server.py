"""The daemon's web server: the page and its API, on the standard library's
http.server.ThreadingHTTPServer (a thread per connection; the live view is server-sent
events, plain HTTP that every browser reads with EventSource), so a lab PC needs nothing more
than the daemon already has. Every command goes through the service's handle(), as the
control socket's do: the same requests (rigd.service.protocol), the same checks and replies.

Routes; each needs the token (the cookie the first visit sets, or `Authorization: token T`),
else 401 (403 for a wrong token in the URL):
  GET  /?token=T              the token checked, the cookie set, redirected to /
  GET  /, /static/NAME        the page (static/)
  GET  /api/status            the socket's status reply: what `rigd status --json` prints
  GET  /api/events            server-sent events, RATE_HZ a second: {"seq", "wall_s", "status"}
  GET  /api/info              the daemon's facts for the page: examples, viewer, runs_dir, limits
  GET  /api/runs              the job history (history.py)
  POST /api/plan              the dry run of a schedule (schedules.py)
  POST /api/CMD               a control command (protocol.COMMANDS but telemetry): the JSON
                              body is the socket request's fields; the reply is the socket's
                              (run: once its job started; 409 while one runs)
  GET  /runs/NAME/report      the run's report (`rigd report`, made when asked; 202 meanwhile)
  GET  /runs/NAME/FILE.rrd    one of the run's recordings, as a download
  GET  /viewer                Rerun's web viewer on the live stream (redirect; 202 while it starts)
Any request from another web page, by its Origin or Sec-Fetch-Site, but a link to /: 403.

No request is held for long (a browser keeps 6 connections to a host, shared by its tabs: held
ones would keep a STOP waiting); at most MAX_THREADS connections, each with HEAD_S for its
request's line and headers, and MAX_CONNECTIONS requests past the token, beyond which only
URGENT ones are served. A connection past MAX_THREADS takes the place of the oldest still
waiting for its request's head (one that never sends a byte holds nothing a STOP needs: as the
TCP control door drops the oldest login); only with none waiting is it refused, 503 at once.
"""
from __future__ import annotations

import errno
import io
import os
import ipaddress
import json
import shutil
import socket
import sys
import tempfile
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib.resources import files
from pathlib import Path
from collections import OrderedDict
from urllib.parse import parse_qs, quote, unquote, urlsplit

from rigd.service import protocol as P
from rigd.service.status_text import STATE_STALE_S
from rigd.web import DEFAULT_PORT  # noqa: F401  (the CLI's default, here beside the server)
from rigd.web.access import Access
from rigd.web.feed import RATE_HZ, Feed
from rigd.web.history import Reports, history, run_folder, served
from rigd.web.schedules import Schedules
from rigd.web.viewer import LiveViewer

STATIC = Path(str(files("rigd.web") / "static"))
TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
         ".css": "text/css; charset=utf-8"}
PAGE_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
            "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
REPORT_CSP = "default-src 'none'; style-src 'unsafe-inline'; img-src data:; frame-ancestors 'none'"
COMMANDS = tuple(c for c in P.COMMANDS if c != "telemetry")   # telemetry streams lines: /api/events here
REPORT_WAIT_S = 1.0                 # a report not made by then: 202 and a page that reloads
KEEPALIVE_S = 1.0
HEAD_S = 10.0                       # a request's line and headers, from accept (or the last reply)
MAX_THREADS = 96                    # connections at once, a thread each; beyond, the oldest waiting dropped
DROP_WAIT_S = 1.0                   # a dropped connection's thread ends in ms (its recv returns at once)
MAX_CONNECTIONS = 32                # requests past the token at once; beyond, only URGENT
URGENT = (("POST", "/api/stop"), ("POST", "/api/estop"), ("GET", "/api/status"))
RUN_START_S = 15.0                  # /api/run answers once its job started, or after this
VIEWER_WAIT_S = 3.0                 # not listening by then: 202 and a page that reloads


def bind_warning(host: str) -> str | None:
    """What to tell the person who asked for the page on an address other than loopback."""
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if loopback:
        return None
    try:                                        # a name that is no address: the bind says so, no warning
        socket.getaddrinfo(host, None, socket.AF_INET)
    except OSError:
        return None
    return (f"--web-bind {host}: the page is open beyond this machine: anyone who reaches it with the token can "
            "move the motor, and plain HTTP carries the token unencrypted")


class WebServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 64
    head_s = HEAD_S
    max_threads = MAX_THREADS
    max_connections = MAX_CONNECTIONS

    def __init__(self, port: int, token: str, host: str = "127.0.0.1"):
        self.token = token
        self.threads = threading.BoundedSemaphore(self.max_threads)
        self.slots = threading.BoundedSemaphore(self.max_connections)
        self.starting = threading.Lock()       # one /api/run at a time past the busy check
        self.service = None
        self.feed: Feed | None = None
        self.viewer = LiveViewer(None)
        self.schedules: Schedules | None = None
        self.runs_root: Path | None = None
        self.reports: Reports | None = None
        self.closing = threading.Event()
        self.run_pending = False               # a run accepted and not yet started
        self._waiting: OrderedDict = OrderedDict()   # connections waiting for a request's head, oldest first
        self._waiting_lock = threading.Lock()
        if ":" in host:                        # an IPv6 address: the server's socket is IPv4
            raise RuntimeError(f"--web-bind {host}: IPv6 is not supported: give 127.0.0.1 (this machine only) "
                               "or an IPv4 address of this machine")
        try:
            super().__init__((host, port), _Handler)       # a failed bind closes the server
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise RuntimeError(f"--web {host}:{port}: in use (another rigd daemon, or another program): "
                                   "choose another --web port") from None
            if exc.errno == errno.EACCES and 0 < port < 1024:
                raise RuntimeError(f"--web {port}: ports below 1024 need root: choose one of 1024 or above "
                                   f"(the default is {DEFAULT_PORT})") from None
            raise RuntimeError(f"--web-bind {host}: {exc.strerror or exc}") from None
        self.host, self.port = host, self.server_address[1]
        self.access = Access(token, self.port)

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.port}/?token={self.token}"

    def attach(self, service, runs_root: Path | None, stream_url: str | None) -> None:
        """The daemon's service, where it records (None: --no-record) and its Rerun stream."""
        self.runs_root = runs_root
        self.schedules = Schedules(service.prepare_schedule, runs_root)
        self.reports = Reports(Path(tempfile.mkdtemp(prefix="rigd-web-reports-")))
        self.viewer = LiveViewer(stream_url)
        self.feed = Feed(lambda: service.handle({"cmd": "status"}))
        self.service = service

    def waiting(self, conn, yes: bool) -> None:
        """Mark a connection as waiting for its request's head (droppable), or not."""
        with self._waiting_lock:
            if yes:
                self._waiting[conn] = None
            else:
                self._waiting.pop(conn, None)

    def _drop_oldest_waiting(self) -> bool:
        with self._waiting_lock:
            if not self._waiting:
                return False
            conn, _ = self._waiting.popitem(last=False)
        try:
            conn.shutdown(socket.SHUT_RDWR)       # its thread's read returns: the thread ends
        except OSError:
            pass
        return True

    def process_request(self, request, client_address) -> None:
        """A thread for the connection, if fewer than max_threads run (each ends within head_s
        of a stalled request, so a client trickling bytes cannot pile them up); else in place
        of the oldest connection waiting for its request's head; else 503 now. Idle connections
        without a token never keep out a STOP."""
        if not self.threads.acquire(blocking=False) and not (
                self._drop_oldest_waiting() and self.threads.acquire(timeout=DROP_WAIT_S)):
            try:
                request.setblocking(False)
                request.send(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
            except OSError:
                pass
            self.shutdown_request(request)
            return
        threading.Thread(target=self._serve, args=(request, client_address), daemon=True).start()

    def _serve(self, request, client_address) -> None:
        try:
            self.finish_request(request, client_address)
        except Exception:
            self.handle_error(request, client_address)
        finally:
            self.shutdown_request(request)
            self.threads.release()

    def handle_error(self, request, client_address) -> None:
        """A browser that went away mid-request is no news; anything else, one line in the
        journal (socketserver's default prints a traceback per connection)."""
        exc = sys.exc_info()[1]
        if isinstance(exc, OSError):
            return
        print(f"rigd serve: warning: web request from {client_address[0]}: {type(exc).__name__}: {exc}",
              file=sys.stderr, flush=True)

    def server_close(self) -> None:
        self.closing.set()
        if self.feed is not None:
            self.feed.close()
        self.viewer.close()
        super().server_close()
        if self.reports is not None:
            shutil.rmtree(self.reports.cache, ignore_errors=True)


class _Deadline(io.RawIOBase):
    """The connection's reads, with one deadline for a request's line and headers: a socket
    timeout alone restarts with each byte, so a byte every few seconds would hold the thread."""

    def __init__(self, sock: socket.socket, idle_s: float):
        self.sock, self.idle_s = sock, idle_s
        self.until: float | None = None

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        wait = self.idle_s
        if self.until is not None:
            wait = min(wait, self.until - time.monotonic())
            if wait <= 0:
                raise TimeoutError("the request's line and headers took too long")
        self.sock.settimeout(wait)
        return self.sock.recv_into(b)


_REFUSED = object()                     # _body's "refused and answered already"


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server_version = "rigd"
    sys_version = ""
    timeout = 30                        # a stalled body or reply: its thread ends after this
    server: WebServer

    def log_message(self, format, *args):   # the daemon's journal is for the rig, not each request
        pass

    def setup(self) -> None:
        super().setup()
        self.rfile.close()
        self._reader = _Deadline(self.connection, self.timeout)
        self.rfile = io.BufferedReader(self._reader)
        self._slot = False

    def handle_one_request(self) -> None:
        self._reader.until = time.monotonic() + self.server.head_s
        self.server.waiting(self.connection, True)
        try:
            super().handle_one_request()
        finally:
            self.server.waiting(self.connection, False)
            self._reader.until = None
            if self._slot:
                self._slot = False
                self.server.slots.release()

    # ------------------------------------------------------------------ replies
    def _send(self, code: int, body: bytes, ctype: str, headers: dict | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        self.send_header("X-Frame-Options", "DENY")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, code: int, obj) -> None:
        self._send(code, (json.dumps(obj) + "\n").encode(), "application/json")

    def _error(self, code: int, message: str, headers: dict | None = None) -> None:
        if self.path.startswith("/api/"):
            self._send(code, (json.dumps(P.error(message)) + "\n").encode(), "application/json", headers)
        else:
            from html import escape
            self._send(code, f"<!DOCTYPE html><meta charset=utf-8><title>rigd</title><p>{escape(message)}</p>\n"
                       .encode(), "text/html; charset=utf-8", headers)

    # ------------------------------------------------------------------ access
    def _admitted(self, query: dict) -> bool:
        """The token or the cookie; else refused (and answered) here."""
        given = query.get("token")
        if given is not None:
            if not self.server.access.token_ok(given[-1]):
                self._error(403, "wrong token: open the URL `rigd serve --web` printed")
                return False
            if self.command == "GET":                # set the cookie, and the token out of the URL
                self._send(302, b"", "text/plain", {"Location": urlsplit(self.path).path,
                                                   "Set-Cookie": self.server.access.set_cookie()})
                return False
        if self.server.access.allowed(self.headers):
            return True
        self._error(401, "no token: open the URL `rigd serve --web` printed (http://HOST:PORT/?token=...), "
                         "or send the header `Authorization: token TOKEN`")
        return False

    def _route(self) -> tuple[str, dict] | None:
        self.server.waiting(self.connection, False)  # its head is in: no longer dropped for a new one
        self._reader.until = None               # the headers are in: a body reads at `timeout`
        self.connection.settimeout(self.timeout)    # and the reply writes so (a last read set less)
        if self.headers.get("Transfer-Encoding"):
            # not read here: its chunks would be read as the next request
            self.close_connection = True
            self._error(411, f"Transfer-Encoding {self.headers['Transfer-Encoding']}: not read here; send the "
                             "body with a Content-Length")
            return None
        url = urlsplit(self.path)
        query = parse_qs(url.query)
        if not self._admitted(query):
            return None
        if not self._from_this_page() and not (self.command == "GET" and url.path == "/"
                                               and self.headers.get("Sec-Fetch-Mode") == "navigate"):
            # the cookie goes with another page's requests too: only a link to the page itself
            page = self.headers.get("Origin") or f"Sec-Fetch-Site: {self.headers.get('Sec-Fetch-Site')}"
            self._error(403, f"refused: a request from another web page ({page}); send commands "
                             "from this page, or from a script with the token header")
            return None
        self._slot = self.server.slots.acquire(blocking=False)
        if not self._slot and (self.command, url.path) not in URGENT:
            self.close_connection = True
            self._error(503, f"too many connections (at most {self.server.max_connections}): only stop, estop "
                             "and status are served now; try again later")
            return None
        if self.server.service is None:
            self._error(503, "the daemon is starting: try again in a moment")
            return None
        return url.path, query

    # ------------------------------------------------------------------ GET
    def do_HEAD(self):
        self._error(405, "HEAD: not served here; GET the page, or the API's routes", {"Allow": "GET, POST"})

    def do_GET(self):
        routed = self._route()
        if routed is None:
            return
        path, query = routed
        if path == "/":
            return self._static("index.html")
        if path.startswith("/static/"):
            return self._static(path.removeprefix("/static/"))
        if path == "/api/status":
            return self._json(200, self.server.service.handle({"cmd": "status"}))
        if path == "/api/events":
            return self._events()
        if path == "/api/info":
            return self._json(200, self._info())
        if path == "/api/runs":
            return self._json(200, {"ok": True, **history(self.server.runs_root, self.server.schedules.known)})
        if path == "/viewer":
            url, why = self.server.viewer.url(VIEWER_WAIT_S)
            if why == LiveViewer.STARTING:
                return self._send(202, b"<!DOCTYPE html><meta charset=utf-8><meta http-equiv=refresh content=2>"
                                  b"<title>rigd viewer</title><p>The Rerun web viewer is starting; this page "
                                  b"reloads.</p>\n", "text/html; charset=utf-8")
            return self._send(302, b"", "text/plain", {"Location": url}) if url else self._error(503, why)
        parts = path.split("/")                 # split, then each part decoded once: %2F is no separator
        if len(parts) == 4 and parts[1] == "runs":
            return self._run_file(unquote(parts[2]), unquote(parts[3]))
        self._error(404, f"{path}: no such page")

    def _static(self, name: str) -> None:
        target = STATIC / name
        if "/" in name or name.startswith(".") or target.suffix not in TYPES or not target.is_file():
            return self._error(404, f"/static/{name}: no such file")
        self._send(200, target.read_bytes(), TYPES[target.suffix], {"Content-Security-Policy": PAGE_CSP})

    def _info(self) -> dict:
        from rigd import __version__
        s = self.server
        return {"ok": True, "version": __version__, "examples": s.schedules.examples(),
                "viewer": s.viewer.stream_url is not None, "stream_url": s.viewer.stream_url,
                "runs_dir": str(s.runs_root) if s.runs_root else None,
                "max_speed_rad_s": s.service.max_speed_rad_s, "rate_hz": RATE_HZ, "commands": list(COMMANDS),
                "urgent_wait_s": P.URGENT_WAIT_S,       # the page's STOP waits as `rigd stop` does
                "state_stale_s": STATE_STALE_S}         # and says "NOT confirmed" as `rigd status` does

    def _events(self) -> None:
        """Server-sent events until the browser goes (a write fails or times out) or the
        daemon closes: each snapshot the feed queued, a comment each second if none."""
        self.close_connection = True
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        feed = self.server.feed
        listener = feed.listen()
        try:
            self.wfile.write(b"retry: 1000\n\n")
            while not listener.closed and not self.server.closing.is_set():
                events = listener.take(KEEPALIVE_S)
                body = "".join(f"data: {e}\n\n" for e in events) if events else ": idle\n\n"
                self.wfile.write(body.encode())
        except OSError:
            pass                                       # the browser went away, or stalled past `timeout`
        finally:
            feed.leave(listener)

    def _run_file(self, name: str, file: str) -> None:
        folder = run_folder(self.server.runs_root, name)
        if folder is None:
            return self._error(404, f"run {name}: no such run folder under {self.server.runs_root}")
        if file == "report":
            report, why = self.server.reports.report(folder, REPORT_WAIT_S)
            if report is None:
                if why == "the report is still being made":
                    return self._send(202, f"<!DOCTYPE html><meta charset=utf-8><meta http-equiv=refresh content=3>"
                                      f"<title>rigd report</title><p>The report of {name} is still being made; this "
                                      "page reloads.</p>\n".encode(), "text/html; charset=utf-8")
                return self._error(500, f"report of {name}: {why}")
            return self._send(200, report.read_bytes(), "text/html; charset=utf-8",
                              {"Content-Security-Policy": REPORT_CSP})
        from rigd.record.run_folder import recording_files
        paths = {p.name: p for p in recording_files(folder) if served(self.server.runs_root, p)}
        if file not in paths:
            return self._error(404, f"run {name}: no recording {file} (it has {', '.join(paths) or 'none'})")
        try:                                    # no link swapped in since the check
            fh = os.fdopen(os.open(paths[file], os.O_RDONLY | os.O_NOFOLLOW), "rb")
        except OSError as exc:
            return self._error(404, f"run {name}: {file}: {exc.strerror}")
        with fh:
            size = fh.seek(0, 2)                      # a live recording grows: what it holds now
            fh.seek(0)
            self.send_response(200)
            self.send_header("Content-Type", "application/octet-stream")
            self.send_header("Content-Length", str(size))
            self.send_header("Content-Disposition", f"attachment; filename*=UTF-8''{quote(f'{name}-{file}')}")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            left = size
            while left > 0:
                chunk = fh.read(min(left, 1 << 20))
                if not chunk:
                    break
                self.wfile.write(chunk)
                left -= len(chunk)

    # ------------------------------------------------------------------ POST
    def do_POST(self):
        routed = self._route()
        if routed is None:
            return
        path, _ = routed
        name = path.removeprefix("/api/") if path.startswith("/api/") else None
        if name != "plan" and name not in COMMANDS:
            return self._error(404, f"{path}: no such command (POST /api/plan, or /api/CMD for CMD one of "
                                    + ", ".join(COMMANDS) + ")")
        body = self._body()
        if body is _REFUSED:
            return
        if name == "plan":
            return self._json(200, self.server.schedules.plan(body))
        if not isinstance(body, dict):
            return self._json(400, self.server.service.handle(body))   # the protocol's own one line
        if "cmd" in body and body["cmd"] != name:
            return self._json(400, P.error(f"cmd {body['cmd']!r} in the body, {name!r} in the URL: give one"))
        if name == "run":
            if "sha256" in body:                   # a schedule the page's dry run checked: its text kept here
                text = self.server.schedules.text(body["sha256"]) if isinstance(body["sha256"], str) else None
                if text is None:
                    return self._json(400, P.error("run: sha256: not a schedule this page has checked since the "
                                                   "daemon started; load its file again"))
                body = {**{k: v for k, v in body.items() if k != "sha256"}, "schedule": text}
            return self._json(*self._start_run(body))
        # the one protocol: the socket's request, its checks and its reply
        reply = self.server.service.handle({**body, "cmd": name}, alive=self._alive)
        self._json(200, reply)

    def _start_run(self, body: dict) -> tuple[int, dict]:
        """A run is answered once its job starts (its end shows in the status stream and the
        history), never held for the run's length: a browser keeps 6 connections to a host, and
        runs held open would keep a STOP waiting for one. Refused, not queued, while a job runs."""
        server, service = self.server, self.server.service
        started, ended = threading.Event(), {}
        with server.starting:
            st = service.status()
            busy = st.get("job") or (st.get("queued") and "a queued job") or (server.run_pending and "a run starting")
            if busy:
                return 409, P.error(f"run: the daemon is busy with {busy}: STOP it, or wait for its end")
            server.run_pending = True

        def job():
            try:
                ended.update(service.handle({**body, "cmd": "run", "progress": True},
                                            on_progress=lambda event: started.set()))
            finally:
                server.run_pending = False
                started.set()
        threading.Thread(target=job, name="rigd-web-run", daemon=True).start()
        started.wait(RUN_START_S)
        if ended:                                   # refused, or over before a first segment
            return 200, ended
        if started.is_set():
            return 200, {"ok": True, "started": True, "text": "started: its end shows in the status and the history"}
        return 202, {"ok": True, "started": False, "text": f"accepted, not started within {RUN_START_S:g} s (a "
                                                          "big schedule being prepared): it shows in the status"}

    def _from_this_page(self) -> bool:
        """False for a browser's POST from another page: the cookie goes with requests from any
        page on this host whatever its port (cookies and SameSite ignore ports), and a form's
        empty POST needs no preflight, so another local web page could clear an e-stop, arm or
        resume a paused run through the person's browser. Browsers name the page in Origin and
        Sec-Fetch-Site on such a request; a script that sends neither is not a browser."""
        origin = self.headers.get("Origin")
        if origin is not None and origin != f"http://{self.headers.get('Host', '')}":
            return False
        return self.headers.get("Sec-Fetch-Site") in (None, "same-origin", "none")

    def _body(self):
        """The request's JSON (an empty body is {}), or _REFUSED once refused in one line (a
        JSON null is a body like [1, 2]: the protocol's own refusal)."""
        try:
            length = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            length = -1
        if length < 0:
            self._json(400, P.error("Content-Length: not a length"))
            return _REFUSED
        if length > P.MAX_LINE:
            self.close_connection = True            # the body is not read: the connection cannot go on
            self._json(413, P.error(f"request longer than {P.MAX_LINE // 1024} KB"))
            return _REFUSED
        ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
        raw = self.rfile.read(length) if length else b""
        if length and ctype != "application/json":
            self._json(415, P.error(f"Content-Type {ctype or 'none'}: send application/json"))
            return _REFUSED
        if not raw.strip():
            return {}
        try:
            return json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):   # RecursionError: nested thousands deep
            self._json(400, P.error("not JSON"))
            return _REFUSED

    def _alive(self) -> bool:
        """False once the browser closed its end (checked while a job waits to start)."""
        sock = self.connection
        try:
            sock.setblocking(False)
            try:
                data = sock.recv(1, socket.MSG_PEEK)
            finally:
                sock.settimeout(self.timeout)
            return data != b""
        except BlockingIOError:
            return True
        except OSError:
            return False
