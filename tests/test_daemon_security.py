"""The control socket's security: where it lives, who may use it, the TCP token, size limits."""
import json
import os
import socket
import stat
import subprocess
import sys
import threading
import time

import pytest

from rigd.service import servers
from rigd.service.protocol import MAX_LINE
from rigd.service.servers import (Client, SocketSecurityError, TcpControlServer, UnixControlServer,
                                  default_socket, prepare_socket_path)


class FakeService:
    """Answers every request ok: the listener is what is under test."""

    def __init__(self):
        self.seen = []

    def handle(self, obj, alive=None, on_progress=None):
        self.seen.append(obj)
        return {"ok": True, "echo": obj.get("cmd") if isinstance(obj, dict) else None}


def test_default_socket_without_xdg_is_in_a_private_per_user_dir(tmp_path, monkeypatch):
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    monkeypatch.setattr(servers.tempfile, "gettempdir", lambda: str(tmp_path))
    path = prepare_socket_path(None)
    assert path == tmp_path / f"rigd-{os.getuid()}" / "rigd.sock" == default_socket()
    assert stat.S_IMODE(os.lstat(path.parent).st_mode) == 0o700


def test_default_socket_uses_xdg_runtime_dir(tmp_path, monkeypatch):
    (tmp_path / "run").mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "run"))
    assert prepare_socket_path(None) == tmp_path / "run" / "rigd.sock"


@pytest.mark.parametrize("how", ["group-readable", "someone else's", "a symlink"])
def test_a_squatted_or_open_socket_dir_is_refused(tmp_path, monkeypatch, how):
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    monkeypatch.setattr(servers.tempfile, "gettempdir", lambda: str(tmp_path))
    d = tmp_path / f"rigd-{os.getuid()}"
    if how == "a symlink":
        (tmp_path / "elsewhere").mkdir(mode=0o700)
        d.symlink_to(tmp_path / "elsewhere")
    else:
        d.mkdir(mode=0o700)
        if how == "group-readable":
            os.chmod(d, 0o750)
        else:
            monkeypatch.setattr(servers, "_uid", lambda: os.getuid() + 1)   # as another user sees it
    with pytest.raises(SocketSecurityError, match="refusing"):
        prepare_socket_path(None)


def test_the_client_refuses_a_socket_that_is_not_the_users_own(tmp_path, monkeypatch):
    d = tmp_path / "d"
    d.mkdir(mode=0o700)
    server = UnixControlServer(d / "rigd.sock", FakeService())
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        assert Client(d / "rigd.sock").call("status")["ok"]
        monkeypatch.setattr(servers, "_uid", lambda: os.getuid() + 1)     # a squatter's socket
        with pytest.raises(SocketSecurityError, match="not you"):
            Client(d / "rigd.sock")
    finally:
        server.shutdown()
        server.server_close()
    if os.getuid() == 0:                            # root can make a real foreign-owned socket
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(tmp_path / "fake.sock"))
        s.listen()
        os.chown(tmp_path / "fake.sock", 12345, 12345)
        out = subprocess.run([sys.executable, "-m", "rigd.cli", "estop", "--socket", str(tmp_path / "fake.sock")],
                             capture_output=True, text=True, timeout=20)
        s.close()
        assert out.returncode == 2 and "not you" in out.stderr and "ok" not in out.stdout


@pytest.fixture
def unix(tmp_path):
    server = UnixControlServer(tmp_path / "rigd.sock", FakeService())
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield tmp_path / "rigd.sock", server.service
    server.shutdown()
    server.server_close()


def test_a_line_over_the_limit_is_refused_and_the_connection_closed(unix):
    path, service = unix
    c = Client(path)
    c.file.write(b'{"cmd": "mark", "text": "' + b"x" * (MAX_LINE + 1000) + b'"}\n')
    c.file.flush()
    reply = json.loads(c.file.readline())
    assert not reply["ok"] and f"longer than {MAX_LINE // 1024} KB" in reply["error"]
    try:
        rest = c.file.readline()
    except ConnectionResetError:    # closed with the long line's tail unread: the kernel resets (seen
        rest = b""                  # beside two busy loops), the reply above already read
    assert rest == b""                               # closed
    assert not any(isinstance(o, dict) and o.get("cmd") == "mark" for o in service.seen)
    c.close()


@pytest.fixture
def tcp():
    server = TcpControlServer(0, FakeService(), token="t" * 32, backoff_s=0.05)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield server
    server.shutdown()
    server.server_close()


def test_tcp_is_loopback_and_the_token_comes_first(tcp):
    port = tcp.server_address[1]
    assert tcp.server_address[0] == "127.0.0.1"
    assert Client(tcp=port, token="t" * 32).call("status")["ok"]
    with pytest.raises(SocketSecurityError, match="bad or missing token"):
        Client(tcp=port, token="wrong")
    # a request instead of the token: refused, and the request was never handed on
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(b'{"cmd": "estop"}\n{"cmd": "estop"}\n')
    f = s.makefile("rb")
    assert "bad or missing token" in json.loads(f.readline())["error"]
    assert f.readline() == b""
    s.close()
    assert all(o.get("cmd") == "status" for o in tcp.service.seen)


def test_an_unauthenticated_peer_cannot_make_the_daemon_read_a_huge_line(tcp):
    port = tcp.server_address[1]
    s = socket.create_connection(("127.0.0.1", port))
    s.settimeout(5)
    sent = 0
    try:
        while sent < 50_000_000:                     # the daemon stops reading after 1 KB
            sent += s.send(b"x" * 65536)
    except (BrokenPipeError, ConnectionResetError, socket.timeout, BlockingIOError):
        pass
    s.close()
    assert sent < 20_000_000                         # kernel buffers, not the daemon, took the rest


def test_bad_tokens_back_off_doubling_each_on_its_own_connection(tcp):
    port = tcp.server_address[1]
    times = []
    for _ in range(3):
        t0 = time.monotonic()
        with pytest.raises(SocketSecurityError):
            Client(tcp=port, token="guess")
        times.append(time.monotonic() - t0)
    assert times[0] >= 0.045 and times[1] >= 0.095 and times[2] >= 0.195
    # parallel guesses each wait their own delay on their own connection (0.4 s and 0.8 s,
    # not 1.2 s one after the other), and the right token meanwhile is answered at once
    done = []
    ts = [threading.Thread(target=lambda: done.append(pytest.raises(SocketSecurityError, Client, tcp=port,
                                                                    token="g")))
          for _ in range(2)]
    t0 = time.monotonic()
    for t in ts:
        t.start()
    assert Client(tcp=port, token="t" * 32).call("status")["ok"]
    for t in ts:
        t.join(30)
    assert len(done) == 2 and time.monotonic() - t0 >= 0.8 - 0.05


def test_the_token_never_comes_from_argv_and_its_file_must_be_private(tmp_path):
    d = tmp_path / "d"
    d.mkdir(mode=0o700)

    def serve(*extra, env=None):
        return subprocess.run([sys.executable, "-m", "rigd.cli", "serve", "--sim", "--no-record",
                               "--socket", str(d / "s.sock"), "--tcp", "0", *extra],
                              capture_output=True, text=True, timeout=30, env=env)
    r = serve("--token", "s3cret-s3cret-s3cret")
    assert r.returncode == 2 and "visible to every user" in r.stderr and "--token-file" in r.stderr
    tok = tmp_path / "token"
    tok.write_text("x" * 32)
    os.chmod(tok, 0o644)
    r = serve("--token-file", str(tok))
    assert r.returncode == 2 and "chmod 600" in r.stderr
