"""Issue 26: `rigd serve --web`, the page's HTTP API, in plain Python against `rigd serve --sim
--web 0` (real time through the virtual rig's pty): the token (URL, cookie, header) or 401/403;
every command through the socket's own request handling (the same reply for the same request);
/api/status the very fields of `rigd status --json`; the live stream at 10+ snapshots a second
whatever a stalled browser does; the dry run's one-line errors those of `rigd run --dry-run`;
a run stopped from the API resumed from the segment it cut; recordings served, nothing outside
the run folders; no request held for long (a run answered when it starts, a report 202), STOP
through a full page, a trickled request cut at its deadline, threads capped; another page's
GETs refused; the dry run refused as the daemon's run is; the cookie per daemon start. One daemon for the module (it starts in seconds; each test leaves it stopped
and disarmed)."""
import http.client
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import pytest

from net_support import free_port, wait_for
from rigd.service.servers import Client
from rigd.web.feed import Feed
from rigd.web.server import WebServer, bind_warning

ROOT = Path(__file__).resolve().parents[1]
RIGD = [sys.executable, "-m", "rigd.cli"]
SHORT = ('name = "web short"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 6\nduration_s = 1\n'
         '[[segment]]\nkind = "hold"\nspeed_rad_s = 7\nduration_s = 30\n')


class Daemon:
    """`rigd serve --sim --web 0` in a folder of its own; its URL read from its journal."""

    def __init__(self, tmp: Path, *extra: str):
        self.tmp = tmp
        tmp.chmod(0o700)                    # the token file goes beside the socket
        self.sock = tmp / "rigd.sock"
        self.log = tmp / "serve.log"
        self.proc = subprocess.Popen([*RIGD, "serve", "--sim", "--web", "0", "--socket", str(self.sock),
                                      "--runs-dir", str(tmp / "runs"), "--serve-port", str(free_port()),
                                      "--twin-preset", "russell-anderson-1977", *extra],
                                     stderr=open(self.log, "w"), stdin=subprocess.DEVNULL)
        line = wait_for(lambda: re.search(r"web page (http://\S+)", self.log.read_text()) or self.proc.poll(), 90,
                        "the daemon's web page line")
        assert not isinstance(line, int), self.log.read_text()
        self.url = line.group(1)
        self.base, self.token = self.url.split("/?token=")
        self.port = int(self.base.rsplit(":", 1)[1])
        wait_for(lambda: self.get("/api/status")[1].get("connected"), 60, "the rig's link")

    def request(self, method: str, path: str, body=None, headers=None, auth: bool = True, timeout_s: float = 30):
        """(status, headers, raw body) of one request on a fresh connection."""
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=timeout_s)
        h = dict(headers or {})
        if auth:
            h["Authorization"] = f"token {self.token}"
        if body is not None and not isinstance(body, bytes):
            body = json.dumps(body).encode()
        if body is not None:
            h.setdefault("Content-Type", "application/json")
        conn.request(method, path, body=body, headers=h)
        r = conn.getresponse()
        out = r.status, dict(r.getheaders()), r.read()
        conn.close()
        return out

    def get(self, path: str, **kw):
        status, _, raw = self.request("GET", path, **kw)
        return status, json.loads(raw)

    def post(self, cmd: str, body=None, **kw):
        status, _, raw = self.request("POST", f"/api/{cmd}", {} if body is None else body, **kw)
        return status, json.loads(raw)

    def socket_call(self, obj: dict) -> dict:
        c = Client(self.sock, timeout=30)
        try:
            c.send(obj)
            return c.readline()
        finally:
            c.close()

    def close(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = Daemon(tmp_path_factory.mktemp("web"))
    yield d
    d.close()


def stopped(daemon):
    status, reply = daemon.post("stop")
    assert status == 200 and reply["ok"], reply


def test_without_the_token_the_page_and_the_api_refuse(daemon):
    for path in ("/", "/static/app.js", "/api/status", "/api/events", "/api/runs", "/viewer"):
        status, _, _ = daemon.request("GET", path, auth=False)
        assert status == 401, path
    status, _, raw = daemon.request("POST", "/api/set_speed", {"rad_s": 5}, auth=False)
    assert status == 401 and json.loads(raw)["ok"] is False
    assert daemon.get("/api/status")[1]["armed"] is False          # the refused command moved nothing
    status, _, _ = daemon.request("GET", "/?token=" + "x" * 43, auth=False)
    assert status == 403
    assert daemon.request("GET", "/", auth=False, headers={"Cookie": f"rigd_web_{daemon.port}=forged"})[0] == 401
    # the printed URL: its token becomes a cookie (HttpOnly, SameSite=Strict) and leaves the URL
    status, headers, _ = daemon.request("GET", f"/?token={daemon.token}", auth=False)
    assert status == 302 and headers["Location"] == "/"
    cookie = headers["Set-Cookie"]
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and daemon.token not in cookie
    status, headers, page = daemon.request("GET", "/", auth=False, headers={"Cookie": cookie.split(";")[0]})
    assert status == 200 and b'id="estop"' in page and "script-src 'self'" in headers["Content-Security-Policy"]


def test_commands_are_the_sockets_own_bad_json_is_one_line(daemon):
    for body, words in ((b"{bad", "not JSON"), (b"[1, 2]", "a request is a JSON object"),
                        (b"null", "a request is a JSON object"),          # null: no reply in 30 s, before
                        (b"[" * 5000 + b"]" * 5000, "not JSON")):          # nested thousands deep
        status, _, raw = daemon.request("POST", "/api/hold", body)
        reply = json.loads(raw)
        assert status == 400 and reply["ok"] is False and reply["error"].startswith(words), reply
        assert "\n" not in reply["error"]
    status, reply = daemon.post("fly")
    assert status == 404 and "no such command" in reply["error"] and "set_speed" in reply["error"]
    status, _, raw = daemon.request("POST", "/api/stop", b"{}", headers={"Content-Type": "text/plain"})
    assert status == 415
    # the same bad request through the socket and through the page: the same one-line reply
    for fields in ({"speed_rad_s": "fast", "duration_s": 1}, {"speed_rad_s": 1e6, "duration_s": 1},
                   {"speed_rad_s": 5, "duration_s": 1, "colour": "red"}):
        status, web = daemon.post("hold", fields)
        assert status == 200 and web["ok"] is False
        assert web == daemon.socket_call({"cmd": "hold", **fields}), fields
    status, reply = daemon.post("hold", {"cmd": "ramp"})
    assert status == 400 and "give one" in reply["error"]


def shape(obj):
    """The keys of a JSON value, nested (what must match, whatever the values now)."""
    if isinstance(obj, dict):
        return {k: shape(v) for k, v in obj.items()}
    return type(obj).__name__ if isinstance(obj, (list, str, bool)) else "number-or-null"


def test_api_status_is_rigd_status_json(daemon):
    cli = subprocess.run([*RIGD, "status", "--json", "--socket", str(daemon.sock)], capture_output=True, text=True,
                         timeout=60)
    assert cli.returncode == 0, cli.stderr
    status, web = daemon.get("/api/status")
    cli = json.loads(cli.stdout)
    assert status == 200 and shape(web).keys() == shape(cli).keys()
    assert web["twin"].keys() == cli["twin"].keys() and web["link"].keys() == cli["link"].keys()
    for key in ("run_folder", "rig_state", "connected", "estop", "armed"):
        assert web[key] == cli[key], key
    assert web["twin"]["preset"] == cli["twin"]["preset"] == "russell-anderson-1977"


def test_hold_stop_and_estop_from_the_api_are_confirmed_by_the_rig(daemon):
    status, reply = daemon.post("set_speed", {"rad_s": 8.0})
    assert status == 200 and reply["ok"], reply
    wait_for(lambda: abs(daemon.get("/api/status")[1]["speed_rad_s"] - 8.0) < 0.2, 20, "the motor at 8 rad/s")
    status, reply = daemon.post("stop")
    assert reply["ok"] and re.fullmatch(r"stop confirmed by the rig in \d+ ms", reply["text"]), reply
    st = daemon.get("/api/status")[1]
    assert not st["armed"] and st["setpoint_rad_s"] == 0.0 and st["stop_confirmed"] is True
    status, reply = daemon.post("estop")
    assert reply["ok"] and re.fullmatch(r"e-stop confirmed by the rig in \d+ ms", reply["text"]), reply
    assert daemon.get("/api/status")[1]["estop"] is True
    assert "e-stop latched" in daemon.post("hold", {"speed_rad_s": 5, "duration_s": 1})[1]["error"]
    assert daemon.post("arm")[1]["ok"] is False
    assert daemon.post("clear_estop")[1]["ok"] is True
    reply = daemon.post("arm")[1]
    assert reply["ok"] and reply["text"] == "armed (confirmed by the rig)"
    stopped(daemon)


def read_events(daemon, n: int, timeout_s: float = 30) -> list[dict]:
    conn = http.client.HTTPConnection("127.0.0.1", daemon.port, timeout=timeout_s)
    conn.request("GET", "/api/events", headers={"Authorization": f"token {daemon.token}"})
    r = conn.getresponse()
    assert r.status == 200 and r.getheader("Content-Type") == "text/event-stream"
    events = []
    while len(events) < n:
        line = r.fp.readline()
        assert line, "the stream ended"
        if line.startswith(b"data: "):
            events.append(json.loads(line[6:]))
    conn.close()
    return events


def test_the_live_stream_keeps_its_rate_beside_a_stalled_browser(daemon):
    """A browser that stops reading (its socket's buffers full) holds up neither the stream
    of another page nor the daemon's jobs: at least 10 snapshots a second by the daemon's own
    stamps, and a job started meanwhile runs to its end."""
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.connect(("127.0.0.1", daemon.port))
    stalled.sendall(f"GET /api/events HTTP/1.1\r\nHost: x\r\nAuthorization: token {daemon.token}\r\n\r\n".encode())
    try:
        reply = {}
        job = threading.Thread(target=lambda: reply.update(daemon.post("hold", {"speed_rad_s": 6.0, "duration_s": 1.0,
                                                                                "end": "stop"})[1]))
        job.start()
        events = read_events(daemon, 40)
        job.join(60)
        assert reply.get("ok") and reply["segments"][0]["setpoint_rad_s"] == 6.0, reply
        stamps = [e["wall_s"] for e in events]
        rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
        assert rate >= 10.0, rate
        assert [e["seq"] for e in events] == sorted(e["seq"] for e in events)
        assert events[-1]["status"].keys() == daemon.get("/api/status")[1].keys()
    finally:
        stalled.close()


def test_a_listener_that_never_reads_keeps_only_the_newest_snapshots():
    n = {"calls": 0}

    def status():
        n["calls"] += 1
        return {"n": n["calls"]}
    feed = Feed(status, rate_hz=200.0, kept=4)
    try:
        idle = feed.listen()
        wait_for(lambda: idle.dropped >= 20, 20, "snapshots to pile up")
        feed.close()                        # nothing more put: what it kept and dropped stay as read
        kept = [json.loads(e)["status"]["n"] for e in idle.take(0)]
        assert len(kept) == 4 and kept == list(range(kept[0], kept[0] + 4))
        assert kept[-1] == idle.dropped + 4                     # the newest, not the first
    finally:
        feed.close()


def cli_error(tmp: Path, name: str, text: str) -> str:
    (tmp / name).write_text(text)
    p = subprocess.run([*RIGD, "run", name, "--dry-run"], cwd=tmp, capture_output=True, text=True, timeout=60)
    error = p.stderr.strip().removeprefix("rigd: error: ")
    assert p.returncode == 2 and all(line.startswith(f"{name}: ") for line in error.splitlines()), p.stderr
    return error


def test_the_dry_run_is_rigd_runs_with_its_errors_line_for_line(daemon, tmp_path):
    for name, text in (("broken.toml", "name = 'x'\n[[segment]\n"),
                       ("typo.toml", "name = 'x'\n[[segment]]\nkind = 'hold'\nspeed_rad_s = 5\nduraton_s = 1\n"),
                       ("fast.toml", "name = 'x'\n[[segment]]\nkind = 'hold'\nspeed_rad_s = 500\nduration_s = 1\n")):
        reply = daemon.post("plan", {"schedule": text, "name": name})[1]
        assert reply == {"ok": False, "error": cli_error(tmp_path, name, text)}, name
    example = ROOT / "examples" / "thesis-experiment.toml"
    cli = subprocess.run([*RIGD, "run", str(example), "--dry-run", "--json"], capture_output=True, text=True,
                         timeout=60)
    reply = daemon.post("plan", {"example": example.name})[1]
    assert reply["ok"] and reply["plan"] == json.loads(cli.stdout) and len(reply["plan"]["segments"]) == 42
    assert example.name in daemon.get("/api/info")[1]["examples"]
    assert "no such example" in daemon.post("plan", {"example": "../pyproject.toml"})[1]["error"]


def test_a_stopped_run_resumes_from_the_segment_it_cut(daemon):
    plan = daemon.post("plan", {"schedule": SHORT, "name": "short.toml"})[1]
    assert plan["ok"], plan

    def run(**fields):
        status, reply = daemon.post("run", {"schedule": SHORT, **fields})
        assert status == 200 and reply["ok"] and reply["started"], reply

    def at_segment(path):
        p = daemon.get("/api/status")[1]["progress"]
        return p is not None and p["segment"] == path and p["segment_elapsed_s"] > 0.3

    def history():
        return daemon.get("/api/runs")[1]["runs"][0]["jobs"]

    def ended(n):                               # the run's end: in the history, as the page reads it
        jobs = history()                        # (the daemon is the module's: earlier tests' jobs are there too)
        return len(jobs) >= n and jobs[0]["status"] not in (None, "running") and jobs

    before = len(history())
    run()
    wait_for(lambda: at_segment("2"), 30, "the run's second hold")
    stopped(daemon)
    jobs = wait_for(lambda: ended(before + 1), 30, "the stopped run in the history")
    assert jobs[0]["cut_segment"]["segment"] == "2", jobs
    folder = Path(daemon.get("/api/status")[1]["run_folder"]).name
    again = daemon.post("plan", {"sha256": plan["sha256"], "run": folder})[1]
    assert again["resume"]["segment"] == "2" and "which it cut" in again["resume"]["words"], again
    run(from_segment=again["resume"]["segment"])
    wait_for(lambda: at_segment("2"), 90, "the resumed run at its second hold")
    stopped(daemon)
    jobs = wait_for(lambda: ended(before + 2), 30, "the resumed run in the history")
    assert jobs[0]["cut_segment"]["segment"] == "2", jobs
    assert [j["schedule"]["from_index"] for j in jobs[:2]] == [1, 0] and jobs[1]["schedule"]["known"]


def test_history_serves_the_recordings_and_nothing_outside_the_run_folders(daemon):
    runs = daemon.get("/api/runs")[1]["runs"]
    session = runs[0]
    assert session["folder"] == Path(daemon.get("/api/status")[1]["run_folder"]).name
    rrd = session["recordings"][-1]
    status, headers, raw = daemon.request("GET", rrd["url"])
    assert status == 200 and "attachment" in headers["Content-Disposition"]
    assert len(raw) == int(headers["Content-Length"]) > 0 and raw[:4] == (daemon.tmp / "runs" / session["folder"]
                                                                            / rrd["name"]).read_bytes()[:4]
    for path in (f"/runs/{session['folder']}/run.json", f"/runs/{session['folder']}/..%2Frun.json",
                 "/runs/../report", "/runs/nope/report", "/static/../server.py", "/static/.hidden.js"):
        assert daemon.request("GET", path)[0] == 404, path


def test_a_busy_or_bad_web_port_is_one_line_and_other_addresses_are_warned(tmp_path):
    tmp_path.chmod(0o700)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        for web, words in ((str(port), f"127.0.0.1:{port}: in use"), ("70000", "--web 70000: a TCP port")):
            p = subprocess.run([*RIGD, "serve", "--sim", "--web", web, "--socket", str(tmp_path / "s.sock"),
                                "--runs-dir", str(tmp_path / "runs"), "--serve-port", str(free_port())],
                               capture_output=True, text=True, timeout=60)
            assert p.returncode == 2 and words in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not (tmp_path / "runs").exists() and not (tmp_path / "rigd.token").exists()
    assert bind_warning("127.0.0.1") is None and bind_warning("localhost") is None
    assert "open beyond this machine" in bind_warning("0.0.0.0") and "unencrypted" in bind_warning("192.168.1.5")


def test_the_wheel_carries_the_page():
    """pyproject's package data names every file of the page (tests/test_packaging.py builds
    the wheel from that list)."""
    import fnmatch
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    globs = meta["package-data"]["rigd.web"]
    static = sorted(p.relative_to(ROOT / "rigd" / "web").as_posix() for p in (ROOT / "rigd" / "web" / "static").iterdir())
    assert "rigd.web" in meta["packages"] and static == ["static/app.js", "static/feed-worker.js",
                                                                  "static/index.html", "static/style.css"]
    assert all(any(fnmatch.fnmatch(f, g) for g in globs) for f in static)


def test_a_post_from_another_web_page_is_refused(daemon):
    """The cookie goes with requests from any page on this host, whatever its port (cookies and
    SameSite ignore ports), and a form's empty POST needs no preflight: another local web page
    must not clear an e-stop, arm or resume a paused run through the person's browser. Browsers
    name the page in Origin (and Sec-Fetch-Site) on such a request; this page's own pass."""
    assert daemon.post("estop")[1]["ok"]
    other = {"Origin": "http://127.0.0.1:1", "Sec-Fetch-Site": "same-site"}
    for headers in (other, {"Sec-Fetch-Site": "cross-site"}, {"Origin": "null"}):
        status, _, raw = daemon.request("POST", "/api/clear_estop", b"", headers=headers)
        reply = json.loads(raw)
        assert status == 403 and "another web page" in reply["error"] and "\n" not in reply["error"], (headers, reply)
    assert daemon.get("/api/status")[1]["estop"] is True                    # nothing changed
    own = {"Origin": daemon.base, "Sec-Fetch-Site": "same-origin"}
    status, _, raw = daemon.request("POST", "/api/clear_estop", b"", headers=own)
    assert status == 200 and json.loads(raw)["ok"], raw
    assert daemon.get("/api/status")[1]["estop"] is False
    # leave the module's daemon as found: after an e-stop a run waits for an explicit arm (a test
    # that ran next on this worker was refused "tripped (e-stop cleared): re-arm")
    assert daemon.post("arm")[1]["ok"]
    stopped(daemon)


def test_stop_gets_through_beside_a_run_a_report_and_more_runs(daemon):
    """No request is held for long (a browser keeps 6 connections to a host, shared by its
    tabs): a run is answered once it starts, a second one refused rather than queued, a
    report not yet made answered 202 at once; STOP meanwhile confirmed."""
    long = 'name = "web long"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 6\nduration_s = 600\n'
    daemon.post("arm")                                  # whatever the test before left latched
    t0 = time.monotonic()
    status, reply = daemon.post("run", {"schedule": long}, timeout_s=20)
    assert status == 200 and reply["ok"] and reply["started"], reply
    assert daemon.get("/api/status")[1]["job"] == "run"
    folder = Path(daemon.get("/api/status")[1]["run_folder"]).name
    status, _, page = daemon.request("GET", f"/runs/{folder}/report", timeout_s=10)
    assert status in (200, 202), status                 # 202: "still being made; this page reloads"
    for _ in range(5):
        status, reply = daemon.post("run", {"schedule": long}, timeout_s=10)
        assert status == 409 and "busy with run" in reply["error"], reply
    status, reply = daemon.post("stop", timeout_s=10)
    assert reply["ok"] and reply["confirmed"] and "stop confirmed by the rig" in reply["text"], reply
    wait_for(lambda: daemon.get("/api/status")[1]["job"] is None, 20, "the run's end")
    assert time.monotonic() - t0 < 60


def test_a_full_page_still_answers_stop_and_status(daemon):
    """Requests past the token at once are capped; beyond the cap only stop, estop and status
    are served (a full page must never keep the owner from stopping the motor)."""
    streams = []

    def fill() -> bool:
        """Streams until one is refused: all of the cap ours (a stream of a test before may
        take a moment to notice its client gone)."""
        while streams:
            streams.pop().close()
        for _ in range(WebServer.max_connections + 1):
            c = http.client.HTTPConnection("127.0.0.1", daemon.port, timeout=30)
            c.request("GET", "/api/events", headers={"Authorization": f"token {daemon.token}"})
            r = c.getresponse()                     # the stream's socket is the response's
            if r.status != 200:
                assert r.status == 503 and b"too many connections" in r.read()
                r.close()
                return len(streams) == WebServer.max_connections
            streams.append(r)
        raise AssertionError(f"{len(streams)} streams at once: no cap")
    try:
        wait_for(fill, 20, f"{WebServer.max_connections} streams of this test's, and no more")
        status, reply = daemon.get("/api/runs")
        assert status == 503 and "too many connections" in reply["error"], reply
        assert daemon.get("/api/status")[0] == 200
        status, reply = daemon.post("stop")
        assert status == 200 and reply["ok"] and reply["confirmed"], reply
    finally:
        for r in streams:
            r.close()
    wait_for(lambda: daemon.get("/api/runs")[0] == 200, 20, "a slot free again")


class _Tiny(WebServer):
    head_s = 0.5
    max_threads = 4


def test_a_trickled_request_ends_at_its_deadline_and_threads_are_capped(capsys):
    """One deadline for a request's line and headers (a socket timeout restarts with each
    byte, so one byte every few seconds held a thread for ever), and no more threads than
    max_threads: one more connection takes the place of the oldest idle one."""
    server = _Tiny(0, "t" * 43)
    threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    try:
        slow = socket.create_connection(("127.0.0.1", server.port), timeout=10)
        t0 = time.monotonic()
        closed = False
        while time.monotonic() - t0 < 10 and not closed:
            try:
                slow.sendall(b"G")
                slow.settimeout(0.1)
                closed = slow.recv(1) == b""
            except TimeoutError:
                pass
            except OSError:
                closed = True
        assert closed and time.monotonic() - t0 < 5, "the trickled request was not cut at its deadline"
        slow.close()
        wait_for(lambda: server.threads._value == server.max_threads, 10, "its thread gone")
        idle = [socket.create_connection(("127.0.0.1", server.port), timeout=10) for _ in range(server.max_threads)]
        one_more = socket.create_connection(("127.0.0.1", server.port), timeout=10)
        assert idle[0].recv(100) == b"", "past max_threads: the oldest waiting connection dropped for the new one"
        wait_for(lambda: server.threads._value == 0, 10, "the new connection's thread")
        for s in (one_more, *idle):
            s.close()
        # a client gone mid-reply is no traceback in the journal; anything else one line
        for exc in (ConnectionResetError(104, "reset"), BrokenPipeError(32, "pipe"), ValueError("odd")):
            try:
                raise exc
            except Exception:
                server.handle_error(None, ("127.0.0.1", 1))
        err = capsys.readouterr().err
        assert err == "rigd serve: warning: web request from 127.0.0.1: ValueError: odd\n", err
    finally:
        server.shutdown()
        server.server_close()


def test_a_get_from_another_web_page_is_refused_but_a_link_to_the_page(daemon):
    """The GETs that do something (a report made, the viewer started) are refused from another
    page, as POSTs are; a link from elsewhere to the page itself opens it."""
    folder = Path(daemon.get("/api/status")[1]["run_folder"]).name
    for path, headers in ((f"/runs/{folder}/report", {"Sec-Fetch-Site": "same-site", "Sec-Fetch-Mode": "navigate"}),
                          ("/viewer", {"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "no-cors"}),
                          ("/api/status", {"Origin": "http://127.0.0.1:1"})):
        status, _, raw = daemon.request("GET", path, headers=headers)
        assert status == 403 and b"another web page" in raw, (path, status, raw)
    status, _, _ = daemon.request("GET", "/", headers={"Sec-Fetch-Site": "cross-site", "Sec-Fetch-Mode": "navigate"})
    assert status == 200


def test_the_dry_run_refuses_what_the_daemon_would(tmp_path):
    """The page's dry run is the daemon's own run preparation: a schedule whose abort needs the
    twin's tip radius, on a daemon that runs no twin (--no-record), is refused by both alike."""
    text = ('name = "t"\n[abort]\ntip_radius_m = [0.2, 0.6]\n[[segment]]\nkind = "hold"\n'
            'speed_rad_s = 5\nduration_s = 1\n')
    bare = Daemon(tmp_path, "--no-record")
    try:
        plan = bare.post("plan", {"schedule": text, "name": "tip.toml"})[1]
        run = bare.post("run", {"schedule": text})[1]
        assert plan["ok"] is False and run["ok"] is False, (plan, run)
        assert plan["error"].startswith("tip.toml: ") and run["error"].startswith("run: schedule: ")
        assert plan["error"].removeprefix("tip.toml: ") == run["error"].removeprefix("run: schedule: ")
        assert "lockstep twin" in plan["error"], plan
        assert bare.get("/api/info")[1]["viewer"] is False and bare.request("GET", "/viewer")[0] == 503
    finally:
        bare.close()


def test_a_resume_names_only_a_run_folder(daemon):
    """`run` in a plan is a run folder's bare name: ".." is not the runs folder's parent, even
    where that holds a run.json."""
    (daemon.tmp / "run.json").write_text("{}")
    try:
        sha = daemon.post("plan", {"schedule": SHORT, "name": "short.toml"})[1]["sha256"]
        for run in ("..", ".", "../runs"):
            reply = daemon.post("plan", {"sha256": sha, "run": run})[1]
            assert reply["ok"] and reply["resume"] is None, reply
            assert reply["resume_refused"] == f"plan: run {run!r}: no run folder of that name under {daemon.tmp / 'runs'}"
    finally:
        (daemon.tmp / "run.json").unlink()


def test_a_cookie_lasts_only_as_long_as_the_daemon():
    """The cookie is the token's HMAC with a secret of this start: a copied cookie is refused by
    the next daemon, though it has the same token (its file outlives restarts)."""
    from rigd.web.access import Access
    first, again = Access("t" * 43, 8787), Access("t" * 43, 8787)
    cookie = first.set_cookie().split(";")[0]
    assert first.allowed({"Cookie": cookie}) and not again.allowed({"Cookie": cookie})
    assert again.allowed({"Authorization": "token " + "t" * 43})


def test_the_history_reads_only_the_newest_run_folders(tmp_path, monkeypatch):
    """A lab's runs folder holds thousands of runs: the page's history opens the run.json of
    the newest LISTED only (by the folder's name, which starts with its start time), and lists
    them as `rigd runs` orders them."""
    from rigd.service.runs_cli import list_runs
    from rigd.web.history import LISTED, history
    for i in range(LISTED + 30):
        folder = tmp_path / f"20260101-{i // 60:02d}{i % 60:02d}00-run"
        folder.mkdir()
        (folder / "run.json").write_text(json.dumps({"name": "run", "status": "completed", "start_wall": 1e9 + i,
                                                     "end_wall": 1e9 + i + 1}))
    expected = [r["folder"] for r in list_runs(tmp_path)[-LISTED:][::-1]]
    reads = []
    read_text = Path.read_text
    monkeypatch.setattr(Path, "read_text", lambda self, *a, **k: (reads.append(self.name), read_text(self, *a, **k))[1])
    rows = history(tmp_path, lambda sha: False)["runs"]
    assert [r["folder"] for r in rows] == expected and reads.count("run.json") == LISTED, len(reads)


def test_a_dry_run_is_worked_out_once_per_text():
    """A shape schedule's dry run takes seconds of a core: the same file again (the page
    reloaded, a resume offered) is the kept plan; another file, or a refused one, is worked out."""
    from rigd.web.schedules import Schedules
    seen = []
    schedules = Schedules(lambda schedule, source: seen.append(source), None)
    first = schedules.plan({"schedule": SHORT, "name": "a.toml"})
    again = schedules.plan({"schedule": SHORT, "name": "a.toml"})
    assert first["ok"] and again == first and seen == ["a.toml"]
    assert schedules.plan({"sha256": first["sha256"]})["plan"] == first["plan"] and seen == ["a.toml"]
    assert schedules.plan({"schedule": SHORT, "name": "b.toml"})["ok"] and seen == ["a.toml", "b.toml"]
    assert not schedules.plan({"schedule": "name = 'x'\n[[segment]\n", "name": "c.toml"})["ok"]


# ------------------------------------------------------------------ issue 26's careless-user probe
class _Rig:
    """What the web server asks of the daemon's service, answering at once."""
    max_speed_rad_s = 50.0

    def __init__(self):
        self.asked = []

    def handle(self, req, alive=None, on_progress=None):
        self.asked.append(req["cmd"] if isinstance(req, dict) else req)
        return {"ok": True, "armed": False, "text": f"{req.get('cmd')} done"} if isinstance(req, dict) else \
            {"ok": False, "error": "a request is a JSON object"}

    def prepare_schedule(self, schedule, source):
        pass


def tiny_server():
    server = _Tiny(0, "t" * 43)
    server.attach(_Rig(), None, None)
    threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
    return server


def raw_request(port: int, data: bytes, timeout_s: float = 10) -> bytes:
    """All a connection gets back for `data` until the server closes it (or the timeout)."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
        s.sendall(data)
        got = b""
        try:
            while chunk := s.recv(65536):
                got += chunk
        except TimeoutError:
            pass
        return got


def test_idle_connections_without_a_token_never_keep_out_a_stop():
    """Before: past MAX_THREADS connections that never sent a byte (a local user's 1100 of
    them), the page's STOP was answered 503 at accept, before its request was read, and the
    hold ran on. Now each new connection takes the place of the oldest waiting for its head."""
    server = tiny_server()
    try:
        idle = [socket.create_connection(("127.0.0.1", server.port), timeout=10) for _ in range(60)]
        stop = (b"POST /api/stop HTTP/1.1\r\nHost: x\r\nAuthorization: token " + b"t" * 43 +
                b"\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
        reply = raw_request(server.port, stop)
        assert reply.startswith(b"HTTP/1.1 200") and b'"stop done"' in reply, reply
        assert server.service.asked == ["stop"]
        assert server.threads._value >= 0 and len(server._waiting) <= server.max_threads
        for s in idle:
            s.close()
    finally:
        server.shutdown()
        server.server_close()


def test_a_null_body_a_chunked_body_and_head_are_answered_in_one_line():
    """Before: a JSON null got no reply (30 s, then closed); a chunked body was ignored, the
    command run as {} and its chunks read as a second request; HEAD / was a 501 HTML page."""
    server = tiny_server()
    auth = b"Authorization: token " + b"t" * 43 + b"\r\n"
    try:
        t0 = time.monotonic()
        status, _, raw = _call(server.port, "POST", "/api/hold", b"null")
        assert status == 400 and json.loads(raw) == {"ok": False, "error": "a request is a JSON object"}, raw
        assert time.monotonic() - t0 < 5
        chunked = (b"POST /api/hold HTTP/1.1\r\nHost: x\r\n" + auth + b"Content-Type: application/json\r\n"
                   b"Transfer-Encoding: chunked\r\n\r\n1f\r\n" + b'{"speed_rad_s":6,"duration_s":1}'[:31] +
                   b"\r\n0\r\n\r\n")
        reply = raw_request(server.port, chunked)
        head, _, body = reply.partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 411") and reply.count(b"HTTP/1.1") == 1, reply
        error = json.loads(body)["error"]
        assert "Transfer-Encoding chunked" in error and "Content-Length" in error and "\n" not in error
        assert server.service.asked == [None]                      # the null's refusal; no hold ran
        reply = raw_request(server.port, b"HEAD / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        assert reply.startswith(b"HTTP/1.1 405") and b"Allow: GET, POST" in reply and reply.endswith(b"\r\n\r\n")
    finally:
        server.shutdown()
        server.server_close()


def _call(port, method, path, body=None):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request(method, path, body=body, headers={"Authorization": "token " + "t" * 43,
                                                   "Content-Type": "application/json"})
    r = conn.getresponse()
    out = r.status, dict(r.getheaders()), r.read()
    conn.close()
    return out


def test_deep_toml_is_one_line_from_plan_and_run(daemon):
    text = "a=" + "[" * 5000 + "]" * 5000
    plan = daemon.post("plan", {"schedule": text, "name": "deep.toml"})[1]
    assert plan == {"ok": False, "error": "deep.toml: not valid TOML: nested too deeply"}, plan
    status, run = daemon.post("run", {"schedule": text})
    assert run["ok"] is False and run["error"].endswith("not valid TOML: nested too deeply"), run
    assert "\n" not in run["error"] and daemon.get("/api/status")[1]["job"] is None


def test_run_folders_by_any_name_and_no_link_out_of_the_runs_folder(daemon):
    """Before: a run folder named "my run" could not be opened (the path was never
    percent-decoded), and links under the runs folder were followed: a run folder linked to
    one outside, and a recording linked to the token file, were served."""
    runs = daemon.tmp / "runs"
    outside = daemon.tmp / "outside"
    outside.mkdir(exist_ok=True)
    (outside / "run.json").write_text("{}")
    (outside / "run.rrd").write_bytes(b"RRF2 outside")
    spaced = runs / "20000101-000000-my run #1"
    spaced.mkdir(exist_ok=True)
    (spaced / "run.json").write_text(json.dumps({"name": "my run", "status": "completed"}))
    (spaced / "run.rrd").write_bytes(b"RRF2 spaced")
    token_file = next(daemon.tmp.glob("*.token"), None) or daemon.sock.with_name("rigd.token")
    try:
        (runs / "evil").symlink_to(outside)
        (spaced / "run.0001.rrd").symlink_to(token_file)
        listed = {r["folder"]: r for r in daemon.get("/api/runs")[1]["runs"]}
        assert "evil" not in listed
        row = listed[spaced.name]
        assert row["report"] == "/runs/20000101-000000-my%20run%20%231/report", row
        assert [f["name"] for f in row["recordings"]] == ["run.rrd"]          # not the link
        status, headers, raw = daemon.request("GET", row["recordings"][0]["url"])
        assert status == 200 and raw == b"RRF2 spaced", (status, raw)
        for path in ("/runs/evil/run.rrd", "/runs/evil/report", f"/runs/{row['report'].split('/')[2]}/run.0001.rrd",
                     "/runs/20000101-000000-my%20run%20%231%2F..%2F..%2Foutside/run.rrd", "/runs/%2E%2E/report"):
            status, _, raw = daemon.request("GET", path)
            assert status == 404 and daemon.token.encode() not in raw, (path, status)
    finally:
        for p in (runs / "evil", spaced / "run.0001.rrd"):
            p.unlink(missing_ok=True)
        shutil.rmtree(spaced)


def test_web_bind_and_port_mistakes_are_one_line_before_any_warning(tmp_path):
    """Before: --web-bind ::1 said "Address family for hostname not supported"; --web-bind
    notahost warned "open beyond this machine" and then failed; --web 1 as a user blamed
    --web-bind 127.0.0.1."""
    user = []
    if os.geteuid() == 0:                   # root may bind port 1: the case is a user's, run as nobody
        import tempfile
        user = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]
        tmp_path = Path(tempfile.mkdtemp(dir="/tmp", prefix="rigd-web-"))   # pytest's parents are root's 0700
        os.chown(tmp_path, 65534, 65534)
    tmp_path.chmod(0o700)
    for args, words in ((["--web", "0", "--web-bind", "::1"], "--web-bind ::1: IPv6 is not supported: give 127.0.0.1"),
                        (["--web", "0", "--web-bind", "notahost"], "--web-bind notahost: "),
                        (["--web", "1"], "--web 1: ports below 1024 need root")):
        p = subprocess.run([*user, *RIGD, "serve", "--sim", *args, "--socket", str(tmp_path / "s.sock"),
                            "--runs-dir", str(tmp_path / "runs"), "--serve-port", str(free_port())],
                           capture_output=True, text=True, timeout=60, cwd=ROOT,
                           env={**os.environ, "HOME": str(tmp_path), "XDG_CONFIG_HOME": str(tmp_path / "config")})
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and words in lines[0], (args, p.stderr)
        assert "open beyond this machine" not in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "runs").exists()
    if user:
        shutil.rmtree(tmp_path)


def test_an_arm_the_rig_does_not_answer_says_arm_refused_once():
    """Before: "arm refused: the rig did not answer setting parameter ... within 1 s: arm refused"."""
    from test_end_states import mute_now, muted_service
    service, device, faults = muted_service()
    for _ in range(50):                         # its telemetry in: the arm gets as far as the limits
        service._tick_between_jobs()
    mute_now(device, faults, for_s=5.0)
    reply = service.handle({"cmd": "arm"})
    assert reply["ok"] is False and reply["text"].count("arm refused") == 1, reply
    assert re.fullmatch(r"arm refused: the rig did not answer setting parameter \w+ within 1 s", reply["text"]), reply


def test_a_long_schedules_dry_run_reply_is_its_first_and_last_rows():
    """Before: a 100000-segment upload's dry run was a 25.6 MB reply (the schedule echoed, every
    row). Now the first and last SHOWN_ROWS rows and the counts; the text stays in the daemon,
    and the page starts it by its sha256."""
    from rigd.web.schedules import SHOWN_ROWS, Schedules
    n = 3 * SHOWN_ROWS
    text = 'name = "long"\n' + "".join(f'[[segment]]\nkind = "hold"\nspeed_rad_s = {1 + i % 5}\nduration_s = 1\n'
                                       for i in range(n))
    schedules = Schedules(lambda schedule, source: None, None)
    reply = schedules.plan({"schedule": text, "name": "long.toml"})
    assert reply["ok"] and "schedule" not in reply, reply.keys()
    plan = reply["plan"]
    assert plan["segment_count"] == n and plan["rows_left_out"] == {"segments": n - 2 * SHOWN_ROWS}
    assert [r["segment"] for r in plan["segments"]] == [str(i + 1) for i in [*range(SHOWN_ROWS),
                                                                            *range(n - SHOWN_ROWS, n)]]
    assert plan["total_s"] == n and len(json.dumps(reply)) < 60_000
    assert schedules.text(reply["sha256"]) == text
    short = schedules.plan({"schedule": SHORT, "name": "short.toml"})["plan"]
    assert "rows_left_out" not in short and len(short["segments"]) == 2


def test_a_run_by_the_sha256_of_its_dry_run(daemon):
    sha = daemon.post("plan", {"schedule": SHORT, "name": "short.toml"})[1]["sha256"]
    status, reply = daemon.post("run", {"sha256": "0" * 64})
    assert status == 400 and "not a schedule this page has checked" in reply["error"], reply
    status, reply = daemon.post("run", {"sha256": sha})
    assert status == 200 and reply["ok"] and reply["started"], reply
    wait_for(lambda: (daemon.get("/api/status")[1]["progress"] or {}).get("segment") == "1", 20, "its first hold")
    stopped(daemon)
    wait_for(lambda: daemon.get("/api/status")[1]["job"] is None, 20, "the run's end")


def test_dry_runs_kept_are_bounded_by_their_segments(monkeypatch):
    """A 100000-segment dry run holds ~140 MB in the daemon: eight of them were a gigabyte.
    The kept ones are bounded by their segments together; the newest is always kept."""
    from rigd.web import schedules as S
    monkeypatch.setattr(S, "KEPT_PLAN_SEGMENTS", 3)
    seen = []
    schedules = S.Schedules(lambda schedule, source: seen.append(source), None)
    for name in ("a.toml", "b.toml", "a.toml", "a.toml"):       # 2 segments each: one kept at a time
        assert schedules.plan({"schedule": SHORT, "name": name})["ok"]
    assert seen == ["a.toml", "b.toml", "a.toml"], seen
