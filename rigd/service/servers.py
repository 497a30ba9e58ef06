"""The daemon's listeners and the client's connection: JSON lines (rigd.service.protocol).

Unix socket (the default): `$XDG_RUNTIME_DIR/rigd.sock`, or without it
`/tmp/rigd-$UID/rigd.sock` in a directory created 0700 and refused if it exists and is not
ours, is a symlink, or is group/world accessible; never a fixed name in a shared directory.
The socket is created 0600 and the daemon checks each peer's uid (SO_PEERCRED); the client
refuses a socket (or a peer) that is not the user's own, so a squatter cannot pose as the
daemon.

TCP (optional): 127.0.0.1 only. The first line of a connection must be {"token": "..."}
(read with a 1 KB limit and a 5 s deadline, before anything else); it is compared with
hmac.compare_digest. A bad token is answered after a delay that doubles per failure from the
same peer (1 s, 2 s, ... 30 s; guesses from a peer are serialized) and the connection closed.

Every connection: a request line is at most 64 KB (longer: an error reply and the connection
closed), at most MAX_CONNECTIONS at once (more: an error reply and closed).
"""
from __future__ import annotations

import hmac
import json
import os
import secrets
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
AUTH_LINE = 1024
AUTH_TIMEOUT_S = 5.0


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


def write_token_file(path: Path) -> str:
    """A fresh random token in a new 0600 file (for a TCP listener given no token)."""
    token = secrets.token_urlsafe(32)
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(token + "\n")
    return token


class _Backoff:
    """Per peer: failed token checks are serialized and each waits longer (doubling)."""

    def __init__(self, base_s: float, max_s: float = 30.0):
        self.base_s, self.max_s = base_s, max_s
        self._lock = threading.Lock()
        self._peers: dict[str, list] = {}        # host -> [lock, next delay]

    def check(self, host: str, ok: bool) -> bool:
        with self._lock:
            entry = self._peers.setdefault(host, [threading.Lock(), self.base_s])
        with entry[0]:                           # one guess at a time from this peer
            if ok:
                entry[1] = self.base_s
                return True
            time.sleep(entry[1])
            entry[1] = min(2 * entry[1], self.max_s)
            return False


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
        if not server.slots.acquire(blocking=False):
            self._reply(P.error(f"too many connections (at most {MAX_CONNECTIONS}): try again later"))
            return
        try:
            if not server.admit(self):
                return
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
                except (json.JSONDecodeError, UnicodeDecodeError):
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
                self._reply(server.service.handle(obj, alive=self._alive))
        except OSError:
            return                                   # the client went away; nothing to answer
        finally:
            server.slots.release()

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
        super().__init__(("127.0.0.1", port), _Handler)   # loopback only
        self._init(service)
        self.token = token
        self.backoff = _Backoff(backoff_s)

    def admit(self, handler) -> bool:
        """The token first, before anything else is read."""
        sock = handler.request
        sock.settimeout(AUTH_TIMEOUT_S)
        try:
            line = handler.rfile.readline(AUTH_LINE)
        except (OSError, socket.timeout):
            return False
        finally:
            sock.settimeout(None)
        given = b""
        try:
            obj = json.loads(line) if line.endswith(b"\n") else None
            if isinstance(obj, dict) and isinstance(obj.get("token"), str):
                given = obj["token"].encode()
        except (json.JSONDecodeError, UnicodeDecodeError):
            pass
        ok = hmac.compare_digest(given, self.token.encode())
        if not self.backoff.check(handler.client_address[0], ok):
            handler._reply(P.error("bad or missing token (the first line must be {\"token\": ...})"))
            return False
        handler._reply({"ok": True})
        return True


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

    def call(self, cmd: str, **args) -> dict:
        return self._roundtrip({"cmd": cmd, **args})

    def close(self):
        for f in (self.file, self.sock):
            try:
                f.close()
            except OSError:
                pass
