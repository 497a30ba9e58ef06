"""The daemon's listeners and the client's connection: JSON lines (rigd.service.protocol).

Unix socket (the default): `$XDG_RUNTIME_DIR/rigd.sock`, or without it
`/tmp/rigd-$UID/rigd.sock` in a directory created 0700 and refused if it exists and is not
ours, is a symlink, or is group/world accessible; never a fixed name in a shared directory.
The socket is created 0600 and the daemon checks each peer's uid (SO_PEERCRED); the client
refuses a socket (or a peer) that is not the user's own, so a squatter cannot pose as the
daemon.

TCP (optional): 127.0.0.1 only. The first line of a connection must be {"token": "..."}
(at most 1 KB, before anything else, within AUTH_TIMEOUT_S of the accept: one deadline for
the whole line, so a byte now and then does not keep a connection alive); it is compared with
hmac.compare_digest. Connections not yet past the token have a pool of their own
(MAX_UNAUTHENTICATED): when it is full, a new one takes the place of one refused for a bad
token, else of the oldest that has not sent a whole line, else it is refused; authenticated
connections are never dropped for them. A bad token is answered after a delay that doubles
per failure in a row on the listener (1 s, 2 s, ... 30 s, starting over after 30 s without
one), waited on that connection's own thread: nothing a correct token needs is held meanwhile.

Every connection: a request line is at most protocol.MAX_LINE (longer: an error reply and the
connection closed), at most MAX_CONNECTIONS authenticated (TCP) or of the user's own (Unix, a pool of
its own) at once; beyond that a connection is still answered one stop, estop or status
(then closed), anything else an error reply and closed.
"""
from __future__ import annotations

import errno
import hmac
import json
import os
import secrets
import select
import socket
import socketserver
import stat
import struct
import tempfile
import threading
import time
from pathlib import Path

from rigd.service import protocol as P

MAX_CONNECTIONS = 32
MAX_UNAUTHENTICATED = 16
AUTH_LINE = 1024
AUTH_TIMEOUT_S = 5.0                # the login deadline, counted from accept
URGENT = frozenset({"stop", "estop", "status"})     # served even when the pool is full
LISTEN_BACKLOG = 128                # a flood must not fill the kernel's queue before the owner


class SocketSecurityError(PermissionError):
    """A socket or directory that is not safely the user's own; str() says what and why."""


def _uid() -> int:
    return os.getuid()


# ---------------------------------------------------------------- where the socket lives
def default_socket() -> Path:
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg:
        return Path(xdg) / "rigd.sock"
    return Path(tempfile.gettempdir()) / f"rigd-{_uid()}" / "rigd.sock"


def private_dir(d: Path, create: bool) -> Path:
    """`d` exists (created 0700 if `create`), is a real directory, ours, and closed to
    group and others; else SocketSecurityError."""
    d = Path(d)
    if create and not d.exists() and not d.is_symlink():
        try:
            os.mkdir(d, 0o700)
        except FileExistsError:
            pass
    try:
        st = os.lstat(d)
    except FileNotFoundError:
        raise SocketSecurityError(f"{d}: no such directory") from None
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISDIR(st.st_mode):
        raise SocketSecurityError(f"{d}: not a directory (a symlink?): refusing to put the control socket there")
    if st.st_uid != _uid():
        raise SocketSecurityError(f"{d}: owned by uid {st.st_uid}, not you (uid {_uid()}): refusing "
                                  "(someone else made it; remove it or set XDG_RUNTIME_DIR)")
    if st.st_mode & 0o077:
        raise SocketSecurityError(f"{d}: mode {stat.S_IMODE(st.st_mode):04o} lets group or others in: "
                                  "refusing (chmod 700 it, or remove it)")
    return d


def prepare_socket_path(path: Path | None) -> Path:
    """The server's socket path, its directory checked (the default one made 0700)."""
    if path is None:
        path = default_socket()
        private_dir(path.parent, create=not os.environ.get("XDG_RUNTIME_DIR"))
    else:
        path = Path(path)
        private_dir(path.parent, create=False)
    return path


def check_socket_owner(path: Path) -> None:
    """The client's check before connecting: a socket, and the user's own."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise FileNotFoundError(2, "no such socket", str(path)) from None
    if not stat.S_ISSOCK(st.st_mode):
        raise SocketSecurityError(f"{path}: not a socket: refusing")
    if st.st_uid != _uid():
        raise SocketSecurityError(f"{path}: owned by uid {st.st_uid}, not you (uid {_uid()}): refusing to "
                                  "talk to it (it may be another user's fake daemon)")


def peer_uid(sock: socket.socket) -> int | None:
    try:
        creds = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    except (OSError, AttributeError):
        return None
    return struct.unpack("3i", creds)[1]


# ---------------------------------------------------------------- tokens
def read_token_file(path: str | Path) -> str:
    path = Path(path)
    try:
        st = os.stat(path)
        text = path.read_text().strip()
    except OSError as exc:
        raise SocketSecurityError(f"--token-file {path}: {exc.strerror}") from None
    if st.st_mode & 0o077:
        raise SocketSecurityError(f"--token-file {path}: mode {stat.S_IMODE(st.st_mode):04o} lets group or "
                                  "others read it: chmod 600 it")
    if len(text) < 16:
        raise SocketSecurityError(f"--token-file {path}: the token is shorter than 16 characters")
    return text


def write_token_file(path: Path, token: str | None = None) -> str:
    """`token` (else a fresh random one) in a new 0600 file (for a TCP listener given no token)."""
    token = token or secrets.token_urlsafe(32)
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(token + "\n")
    return token


class _Backoff:
    """The delay before a bad token is answered: doubling per failure in a row on one listener
    (every loopback client has the same address, so there is no peer to key it on), starting
    over after max_s without a failure. Only the counter is locked: the wait itself is the
    failing connection's (a correct token is never behind it)."""

    def __init__(self, base_s: float, max_s: float = 30.0):
        self.base_s, self.max_s = base_s, max_s
        self._lock = threading.Lock()
        self._next = base_s
        self._last = -float("inf")

    def failed(self) -> float:
        with self._lock:
            now = time.monotonic()
            if now - self._last > self.max_s:
                self._next = self.base_s
            delay, self._last = self._next, now
            self._next = min(2 * self._next, self.max_s)
            return delay


class _Login:
    """A TCP connection between its accept and its token's verdict."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.accepted = time.monotonic()
        self.state = "waiting"                   # waiting (for its line) | checking | refused
        self.dropped = False
        self.wake = threading.Event()            # a dropped connection's backoff ends at once


def _send_nowait(sock: socket.socket, obj) -> None:
    """A last word to a connection being dropped, never waiting on it."""
    try:
        sock.send((json.dumps(obj) + "\n").encode(), socket.MSG_DONTWAIT)
    except OSError:
        pass


# ---------------------------------------------------------------- the connection handler
class _Handler(socketserver.BaseRequestHandler):
    def setup(self):
        self.rfile = self.request.makefile("rb")
        self.wfile = self.request.makefile("wb")

    def finish(self):
        for f in (self.wfile, self.rfile):
            try:
                f.close()
            except OSError:
                pass

    def handle(self):
        server = self.server
        try:
            if not server.admit(self):
                return
            if not server.slots.acquire(blocking=False):
                self._urgent_only()
                return
            try:
                self._serve()
            finally:
                server.slots.release()
        except OSError:
            return                                   # the client went away; nothing to answer

    def _urgent_only(self) -> None:
        """The pool is full: one stop, e-stop or status is still served (a full pool must never
        keep the owner from stopping the motor), anything else refused; then closed."""
        self.request.settimeout(AUTH_TIMEOUT_S)
        try:
            obj = json.loads(self.rfile.readline(P.MAX_LINE + 1))
        except (OSError, ValueError):
            obj = None
        self.request.settimeout(None)
        if isinstance(obj, dict) and obj.get("cmd") in URGENT:
            self._reply(self.server.service.handle(obj, alive=self._alive))
        else:
            self._reply(P.error(f"too many connections (at most {MAX_CONNECTIONS}): only stop, estop and "
                                "status are served now; try again later"))

    def _serve(self) -> None:
        server = self.server
        while True:
            line = self.rfile.readline(P.MAX_LINE + 1)
            if not line:
                return
            if len(line) > P.MAX_LINE:
                self._reply(P.error(f"request longer than {P.MAX_LINE // 1024} KB: closing the connection"))
                return
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):   # nested thousands deep
                self._reply(P.error("not JSON"))
                continue
            if isinstance(obj, dict) and obj.get("cmd") == "telemetry":
                try:
                    req = P.parse(obj)
                except P.BadRequest as exc:
                    self._reply(P.error(str(exc)))
                    continue
                self._stream(req.count)
                continue
            self._reply(server.service.handle(obj, alive=self._alive, on_progress=self._progress))

    def _progress(self, event: dict) -> None:
        """A progress line before a job's reply; raises when the client went away."""
        self.wfile.write((json.dumps({"progress": event}) + "\n").encode())
        self.wfile.flush()

    def _alive(self) -> bool:
        """False once the client closed its end (checked while its job waits to start)."""
        try:
            self.request.setblocking(False)
            try:
                data = self.request.recv(1, socket.MSG_PEEK)
            finally:
                self.request.setblocking(True)
            return data != b""
        except BlockingIOError:
            return True
        except OSError:
            return False

    def _reply(self, obj) -> None:
        try:
            self.wfile.write((json.dumps(obj) + "\n").encode())
            self.wfile.flush()
        except OSError:
            pass                                      # the client went away

    def _stream(self, count: int) -> None:
        for row in self.server.service.telemetry(count):
            self.wfile.write((json.dumps(row) + "\n").encode())
            self.wfile.flush()


class _Server(socketserver.ThreadingMixIn):
    daemon_threads = True
    request_queue_size = LISTEN_BACKLOG

    def _init(self, service):
        self.service = service
        self.slots = threading.BoundedSemaphore(MAX_CONNECTIONS)


class UnixControlServer(_Server, socketserver.UnixStreamServer):
    def __init__(self, path: Path, service):
        path = Path(path)
        private_dir(path.parent, create=False)
        if path.exists() or path.is_symlink():
            try:                                    # a live daemon answers; a stale file does not
                with socket.socket(socket.AF_UNIX) as s:
                    s.connect(str(path))
                raise RuntimeError(f"{path}: a rigd daemon is already serving there")
            except (ConnectionRefusedError, FileNotFoundError):
                path.unlink(missing_ok=True)
        old = os.umask(0o177)                       # the socket is created 0600: owner only
        try:
            super().__init__(str(path), _Handler)
        finally:
            os.umask(old)
        self._init(service)
        self.path = path
        self.token = None

    def admit(self, handler) -> bool:
        uid = peer_uid(handler.request)
        if uid is not None and uid not in (_uid(), 0):
            handler._reply(P.error(f"uid {uid} may not use this daemon"))
            return False
        return True

    def server_close(self):
        super().server_close()
        self.path.unlink(missing_ok=True)


class TcpControlServer(_Server, socketserver.TCPServer):
    allow_reuse_address = True

    def __init__(self, port: int, service, token: str, backoff_s: float = 1.0):
        if not token:
            raise ValueError("a TCP listener needs a token")
        try:
            super().__init__(("127.0.0.1", port), _Handler)   # loopback only
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise RuntimeError(f"127.0.0.1:{port}: in use (another rigd daemon, or another program): "
                                   "choose another --tcp port") from None
            raise
        self._init(service)
        self.token = token
        self.backoff = _Backoff(backoff_s)
        self._logins: dict[socket.socket, _Login] = {}   # accepted, not yet past the token; oldest first
        self._logins_lock = threading.Lock()

    # -- on accept (the serving thread): a place in the pool of logins, or refused
    def verify_request(self, request, client_address) -> bool:
        login = _Login(request)
        request.setblocking(False)              # its token is read by poll, to one deadline
        with self._logins_lock:
            if len(self._logins) >= MAX_UNAUTHENTICATED:
                victim = self._victim()
                if victim is None:
                    _send_nowait(request, P.error(f"too many connections waiting to log in (at most "
                                                  f"{MAX_UNAUTHENTICATED}): try again later"))
                    return False
                self._drop(victim)
            self._logins[request] = login
        return True

    def _victim(self) -> _Login | None:
        """Whose place a new connection takes: one refused for a bad token, else the oldest
        that has not sent a whole line (a client with its token sent is never dropped)."""
        refused = [lg for lg in self._logins.values() if lg.state == "refused"]
        if refused:
            return refused[0]
        for lg in self._logins.values():
            if lg.state == "waiting":
                try:
                    pending = lg.sock.recv(AUTH_LINE, socket.MSG_PEEK | socket.MSG_DONTWAIT)
                except BlockingIOError:
                    pending = b""
                except OSError:
                    return lg
                if b"\n" not in pending:
                    return lg
        return None

    def _drop(self, login: _Login) -> None:
        del self._logins[login.sock]
        login.dropped = True
        login.wake.set()
        if login.state == "waiting":
            _send_nowait(login.sock, P.error("dropped: too many connections waiting to log in; send the token "
                                             "as soon as you connect"))
        try:
            login.sock.shutdown(socket.SHUT_RDWR)   # its thread sees the end at once
        except OSError:
            pass

    def shutdown_request(self, request):
        with self._logins_lock:                 # however its thread ended, its place is free
            self._logins.pop(request, None)
        super().shutdown_request(request)

    # -- on the connection's thread
    def admit(self, handler) -> bool:
        """The token first, before anything else is read, within AUTH_TIMEOUT_S of the accept."""
        sock = handler.request
        with self._logins_lock:
            login = self._logins.get(sock)
        if login is None:                       # dropped before its thread began
            return False
        try:
            line = self._token_line(login)
            if login.dropped:
                return False
            if line is None:
                with self._logins_lock:
                    login.state = "checking"
                sock.settimeout(1.0)
                handler._reply(P.error(f"no token within {AUTH_TIMEOUT_S:g} s of connecting: closing"))
                return False
            if hmac.compare_digest(_given_token(line), self.token.encode()):
                with self._logins_lock:
                    self._logins.pop(sock, None)
                sock.settimeout(None)
                handler._reply({"ok": True})
                return True
            with self._logins_lock:
                login.state = "refused"         # evicted first if the pool fills meanwhile
            login.wake.wait(self.backoff.failed())
            with self._logins_lock:
                if login.dropped:
                    return False
                self._logins.pop(sock, None)
            sock.settimeout(1.0)
            handler._reply(P.error("bad or missing token (the first line must be {\"token\": ...})"))
            return False
        finally:
            with self._logins_lock:
                self._logins.pop(sock, None)

    def _token_line(self, login: _Login) -> bytes | None:
        """The first line, consumed exactly up to its newline (what follows is the protocol's);
        at most AUTH_LINE bytes (a longer one is returned cut, and fails the check); None at
        the deadline or if the connection closed or was dropped. Leaves the login "checking"."""
        sock, buf = login.sock, b""
        deadline = login.accepted + AUTH_TIMEOUT_S
        poller = select.poll()
        poller.register(sock, select.POLLIN)
        while len(buf) < AUTH_LINE:
            left = deadline - time.monotonic()
            if left <= 0 or login.dropped:
                return None
            if not poller.poll(int(left * 1000) + 1):
                continue
            try:
                peek = sock.recv(AUTH_LINE - len(buf), socket.MSG_PEEK)
            except BlockingIOError:
                continue
            if not peek:
                return None
            end = peek.find(b"\n")
            if end < 0:
                buf += sock.recv(len(peek))     # no line yet: nothing of the protocol's is taken
                continue
            with self._logins_lock:             # the line and the state together: _victim peeks
                if login.dropped:
                    return None
                login.state = "checking"
                return buf + sock.recv(end + 1)
        with self._logins_lock:
            login.state = "checking"
        return buf


def _given_token(line: bytes) -> bytes:
    try:
        obj = json.loads(line) if line.endswith(b"\n") else None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
        return b""
    return obj["token"].encode() if isinstance(obj, dict) and isinstance(obj.get("token"), str) else b""


# ---------------------------------------------------------------- the client side
class Client:
    """A connection to a running daemon (JSON lines). Unix: the socket and its peer must be
    the user's own. TCP: sends the token first."""

    def __init__(self, path: str | Path | None = None, tcp: int | None = None, token: str | None = None,
                 timeout: float | None = None):
        if tcp is not None:
            self.sock = socket.create_connection(("127.0.0.1", tcp), timeout=timeout)
        else:
            path = Path(path) if path else default_socket()
            check_socket_owner(path)
            self.sock = socket.socket(socket.AF_UNIX)
            self.sock.settimeout(timeout)
            self.sock.connect(str(path))
            uid = peer_uid(self.sock)
            if uid is not None and uid not in (_uid(), 0):
                self.sock.close()
                raise SocketSecurityError(f"{path}: served by uid {uid}, not you: refusing")
        self.file = self.sock.makefile("rwb")
        if tcp is not None:
            reply = self._roundtrip({"token": token or os.environ.get("RIGD_TOKEN", "")})
            if not reply.get("ok"):
                self.close()
                raise SocketSecurityError(reply.get("error", "token refused"))

    def send(self, obj) -> None:
        self.file.write((json.dumps(obj) + "\n").encode())
        self.file.flush()

    def readline(self) -> dict:
        line = self.file.readline()
        if not line:
            raise ConnectionError("the rigd daemon closed the connection")
        return json.loads(line)

    def _roundtrip(self, obj) -> dict:
        self.send(obj)
        return self.readline()

    def call(self, cmd: str, on_progress=None, **args) -> dict:
        """One request, its reply. `on_progress(event)`: a run asks for progress lines and
        hears each as it comes (rigd.service.protocol, `run`)."""
        if on_progress is None:
            return self._roundtrip({"cmd": cmd, **args})
        self.send({"cmd": cmd, **args, "progress": True})
        failed = None
        while True:
            obj = self.readline()
            if isinstance(obj, dict) and set(obj) == {"progress"}:
                if failed is None:
                    try:
                        on_progress(obj["progress"])
                    except Exception as exc:      # read on to the reply: the connection stays in step
                        failed = exc
                continue
            if failed is not None:
                raise failed
            return obj

    def reply_within(self, timeout: float) -> dict | None:
        """After a call a signal interrupted: its reply when it comes within `timeout` (progress
        lines skipped, and a line the interruption broke), else None. The connection is not
        used after this (a timeout leaves its reader out of step)."""
        self.sock.settimeout(timeout)
        try:
            while True:
                line = self.file.readline()
                if not line:
                    return None
                try:
                    obj = json.loads(line)
                except ValueError:
                    continue
                if isinstance(obj, dict) and "ok" in obj:
                    return obj
        except OSError:                    # the timeout too
            return None

    def close(self):
        for f in (self.file, self.sock):
            try:
                f.close()
            except OSError:
                pass
