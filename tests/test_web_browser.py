"""Issue 26 item 5: the daemon's page (`rigd serve --sim --web`) in a real browser, Debian's
Chromium headless, driven by playwright-core through tests/browser/web.mjs (one command and one
answer at a time, each bounded), on the wall clock through the virtual rig's pty. As a person
at the bench: open the printed URL (the token becomes a cookie and leaves the URL), see live
snapshots (10+ a second by the daemon's stamps), the thesis staircase's dry run from the
examples, upload a schedule (a bad one answered in the CLI's lines, a good one shown as a dry
run), start it and see its progress move, press STOP and read the rig's confirmation, find the
run in the history with its resume offer and open its report; E-STOP, clear-estop and arm from
their buttons (another loopback page cannot clear the e-stop through the browser); six tabs
open and STOP still goes; values shown stale while the daemon is frozen, a STOP to it NOT
confirmed after `rigd stop`'s 20 s, live again when it thaws; a STOP to a dead daemon NOT
confirmed; STOP and E-STOP in view however the page is scrolled, wide or phone-narrow. Without
the token the page and the API refuse; no request of any page leaves loopback. About 40 s here
(20 of them the frozen daemon's STOP)."""
import os
import re
import signal
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from browser_support import HAVE, NodeScript
from test_web import Daemon

pytestmark = pytest.mark.skipif(not HAVE and not os.environ.get("CI"),
                                reason="needs Debian's chromium and playwright-core (see .ci/run)")

# a ramp and a long hold: STOP cuts the hold, so the run's length is the test's, not the schedule's
SCHEDULE = ('name = "web browser"\n[[segment]]\nkind = "ramp"\nto_rad_s = 6\nduration_s = 1\n'
            '[[segment]]\nkind = "hold"\nspeed_rad_s = 6\nduration_s = 60\n')
BAD = 'name = "bad"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 6\nduraton_s = 1\n'


class Page(NodeScript):
    """tests/browser/web.mjs, each answer waited for with a bound."""

    def __init__(self, url: str):
        super().__init__("web.mjs", url)

    def ask(self, cmd: dict | None, timeout_s: float = 30) -> dict:
        answer = super().ask(cmd, timeout_s)
        assert "error" not in answer, (cmd, answer)
        return answer

    def wait(self, expr: str, timeout_s: float = 20, errors: bool = False):
        """EXPR's value once truthy in the page (polled there), else fail with its last value;
        and no page error so far, unless `errors`."""
        got = self.ask({"wait": expr, "timeout_ms": int(timeout_s * 1000)}, timeout_s + 30)
        assert got["ok"], f"the page never showed {expr} in {timeout_s:g} s (last: {got['value']!r})"
        assert errors or got["errors"] == [], got["errors"]
        return got["value"]

    def eval(self, expr: str):
        return self.ask({"eval": expr})["value"]

    def text(self, el_id: str) -> str:
        return self.eval(f"document.getElementById({el_id!r}).textContent")

    def click(self, selector: str) -> None:
        self.ask({"click": selector})


def text_matches(el_id: str, pattern: str) -> str:
    """A page expression: the element's text once it matches `pattern` (a JS regex)."""
    return f"(t => /{pattern}/.test(t) && t)(document.getElementById({el_id!r}).textContent)"


def rate_seen(page) -> tuple[float, float, int]:
    """Snapshots a second the page took in: by the daemon's stamps on them, by the page's own
    clock, and how many of the daemon's were missed between the first and the last."""
    stamps = page.eval("window.rigd.stamps")
    (p0, s0, w0), (p1, s1, w1) = stamps[0], stamps[-1]
    return (len(stamps) - 1) / (w1 - w0), (len(stamps) - 1) / (p1 - p0), (s1 - s0 + 1) - len(stamps)


def in_view(page) -> None:
    """STOP and E-STOP wholly in the window, on top of anything else, the page scrolled to its end."""
    page.eval("window.scrollTo(0, document.scrollingElement.scrollHeight)")
    assert page.eval("document.scrollingElement.scrollWidth <= innerWidth"), "the page scrolls sideways"
    for button in ("stop", "estop"):
        box = page.eval(f"(b => {{ const r = b.getBoundingClientRect(); return [r.left, r.top, r.right, r.bottom,"
                        f" innerWidth, innerHeight, document.elementFromPoint((r.left + r.right) / 2,"
                        f" (r.top + r.bottom) / 2) === b] }})(document.getElementById({button!r}))")
        left, top, right, bottom, width, height, on_top = box
        assert 0 <= left and right <= width and 0 <= top and bottom <= height and on_top, (button, box)


class _OtherPage(BaseHTTPRequestHandler):
    def do_GET(self):
        self.send_response(200)
        self.send_header("Content-Type", "text/html")
        self.send_header("Content-Length", "9")
        self.end_headers()
        self.wfile.write(b"<p>other\n")

    def log_message(self, format, *args):
        pass


def test_the_page_watches_starts_stops_and_looks_back(tmp_path):
    daemon = Daemon(tmp_path)
    base = daemon.base + "/"
    foreign = ThreadingHTTPServer(("127.0.0.1", 0), _OtherPage)     # another web page on this machine
    threading.Thread(target=foreign.serve_forever, daemon=True).start()
    other = f"http://127.0.0.1:{foreign.server_address[1]}"
    t0, laps = time.monotonic(), {}

    def lap(what):
        laps[what] = round(time.monotonic() - t0, 1)
    page = None
    try:
        page = Page(daemon.url)
        ready = page.ask(None, 120)
        assert ready["ready"] and ready["url"] == base, ready          # the token went to a cookie
        assert ready["errors"] == [], ready["errors"]
        lap("page open")

        # live: 10+ snapshots a second; disarmed, the speed is an old estimate, shown stale
        page.wait("window.rigd.stamps.length >= 40", 30)
        by_daemon, by_page, missed = rate_seen(page)
        print(f"snapshots: {by_daemon:.1f}/s by the daemon's stamps, {by_page:.1f}/s by the page's clock, {missed} missed")
        assert by_daemon >= 10 and by_page >= 10, (by_daemon, by_page)
        assert page.text("conn") == "live"
        assert page.eval("document.getElementById('speed').classList.contains('stale')")
        assert re.search(r"^connected, telemetry \d+ Hz; \d+ frames", page.text("link")), page.text("link")

        # the thesis's staircase from the examples: its dry run (the 42 segments of rigd run --dry-run)
        page.ask({"select": "#example", "value": "thesis-experiment.toml"})
        title = page.wait("!document.getElementById('plan-box').hidden && document.getElementById('plan-title').textContent")
        assert "thesis-experiment.toml" in title and "42 segments" in title, title
        assert page.eval("document.querySelectorAll('#plan tbody tr').length") == 42
        # a bad upload: the CLI's lines, each naming the file; a good one: the dry run, then Start
        page.ask({"upload": "#schedule-file", "name": "bad.toml", "text": BAD})
        error = page.wait(text_matches("plan-error", "^bad\\.toml: "))
        # as `rigd run bad.toml --dry-run` says it (tests/test_web.py: line for line): a line per error
        assert all(x.startswith("bad.toml: segment 1 (hold): ") for x in error.splitlines()), error
        assert "duraton_s: unknown field (did you mean duration_s?)" in error, error
        page.ask({"upload": "#schedule-file", "name": "browser.toml", "text": SCHEDULE})
        title = page.wait("!document.getElementById('plan-box').hidden && "
                          + text_matches("plan-title", "browser\\.toml"))
        assert "2 segments" in title, title
        assert page.eval("document.querySelectorAll('#plan tbody tr').length") == 2
        page.click("#start")
        # answered once the job starts, not held for its length (a browser's 6 connections)
        page.wait(text_matches("run-reply", "^web browser: started: its end shows"), 30)
        lap("started")

        # the progress moves, the speed is live
        first = page.wait("(p => p.value > 0 && Number(p.dataset.elapsed))(document.getElementById('progress'))", 30)
        page.wait(f"(p => Number(p.dataset.elapsed) > {first} + 1 && Number(p.dataset.elapsed))"
                          "(document.getElementById('progress'))", 30)
        job = page.text("job")
        assert re.search(r"segment 2 \(hold\), 2 of 2", job), job
        assert re.search(r"elapsed .* s, left .* s", page.text("time-left"))
        assert not page.eval("document.getElementById('speed').classList.contains('stale')")
        assert re.search(r"^russell-anderson-1977: lag \d+\.\d ms, tip radius", page.text("twin")), page.text("twin")
        page.click("#start")                # a second run is refused while one runs, not queued
        page.wait(text_matches("run-reply", "^web browser: not started: a run job is running; STOP it"), 10)

        # the trace draws the speed (its blue) over the last minute
        blue = page.eval("(c => { const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0;"
                         " for (let i = 0; i < d.length; i += 4) n += d[i] === 31 && d[i + 1] === 95 && d[i + 2] === 191;"
                         " return n })(document.getElementById('trace'))")
        assert blue > 50, blue
        # STOP: the rig's confirmation on the page; the job's end in its reply and the history
        page.click("#stop")
        page.wait(text_matches("stop-reply", "^stop confirmed by the rig in \\d+ ms$"), 20)
        folder = Path(daemon.get("/api/status")[1]["run_folder"]).name
        job = page.wait(f"(r => r && r.dataset.folder === {folder!r} && r.querySelector('.job')?.textContent)"
                        "(document.querySelector('#history tbody tr'))", 20)
        assert re.fullmatch(r"#1 “web browser”: interrupted \(preempted: stop; motor stopped \(stop confirmed by the "
                            r"rig in \d+ ms\)\), 1 segment finished; cut segment 2 resume…", job), job
        lap("stopped, in the history")
        # "resume…" on the cut job: the dry run again, offering to go on from the segment it cut
        page.click("#history tbody tr:first-child button.resume")
        offer = page.wait("(b => !b.hidden && b.textContent)(document.getElementById('resume-run'))", 20)
        assert re.fullmatch(r"Resume from segment 2 .*which it cut.*", offer), offer
        # its report opens: rigd report of the daemon's session, this job in it
        report = page.ask({"open": "#history tbody tr:first-child a[href$='/report']", "timeout_ms": 90000}, 150)
        assert report["status"] == 200 and report["url"] == f"{base}runs/{folder}/report", report
        assert report["title"].startswith("rigd report") and folder in report["text"], report
        assert re.search(r"job 1: run 'web browser'\s+interrupted", report["text"]), report["text"]
        lap("report")

        # E-STOP latches (confirmed), clear-estop and arm from their buttons
        page.click("#estop")
        page.wait(text_matches("stop-reply", "^e-stop confirmed by the rig in \\d+ ms$"), 20)
        page.wait(text_matches("safety", "E-STOP LATCHED"), 10)
        # another web page on this machine cannot clear it through this browser (the cookie goes
        # to every port of 127.0.0.1): the daemon refuses a POST from another origin
        sent = page.ask({"foreign": f"{other}/", "post": f"{base}api/clear_estop"})["sent"]
        assert sent == "sent" and daemon.get("/api/status")[1]["estop"] is True, sent
        page.click("#clear-estop")
        page.wait(text_matches("command-reply", "^clear-estop: clear e-stop confirmed by the rig in \\d+ ms"), 20)
        page.click("#arm")
        page.wait(text_matches("command-reply", "^arm: armed \\(confirmed by the rig\\)$"), 20)
        # armed, the loop's view of the rig old: "NOT confirmed since", as `rigd status` says it
        shown = page.eval("(() => { show({...window.rigd.last, armed: true, estop: false, tripped: null, "
                          "state_age_s: 2.04}, window.rigd.stamps.at(-1)[2]); "
                          "return document.getElementById('safety').textContent; })()")
        assert shown.startswith("armed as of 2.0 s ago, NOT confirmed since"), shown

        # six tabs of the page in one browser (HTTP/1.1: 6 connections to a host): all live, and
        # STOP goes (with a stream per tab the sixth never loaded and STOP waited for ever)
        live = page.ask({"tabs": 5, "timeout_ms": 20000}, 120)["live"]
        assert len(live) == 5 and min(live) > 0, live
        page.click("#stop")
        page.wait(text_matches("stop-reply", "^stop confirmed by the rig in \\d+ ms$"), 20)
        page.ask({"close_tabs": True})                  # six pages drawing 20 times a second: the test's CPU
        lap("six tabs")

        # without the token: the page and the API refuse
        refused = page.ask({"fresh": base})
        assert refused == {"status": 401, "api_status": 401}, refused
        assert page.ask({"fresh": daemon.base + "/?token=wrong"})["status"] == 403

        # a daemon frozen mid-run: every value stale, the job's too; a STOP waits as `rigd stop`
        # does (20 s) and then says NOT confirmed; thawed: live again (and the STOP goes)
        status, reply = daemon.post("run", {"schedule": SCHEDULE})
        assert status == 200 and reply["started"], reply
        page.wait(text_matches("job", "segment"), 20)
        os.kill(daemon.proc.pid, signal.SIGSTOP)
        try:
            note = page.wait("(n => !n.hidden && n.textContent)(document.getElementById('stale-all'))", 10)
            assert "all values stale" in note
            for el in ("rig-state", "safety", "speed", "setpoint", "duty", "link", "twin", "job", "progress",
                       "time-left"):
                assert page.eval(f"document.getElementById({el!r}).classList.contains('stale')"), el
            page.click("#stop")
            # meanwhile: STOP and E-STOP in view wherever the page is scrolled
            assert page.eval("document.scrollingElement.scrollHeight > innerHeight + 200")
            in_view(page)
            page.wait(text_matches("stop-reply", "^stop NOT confirmed: the daemon did not answer in 20 s \\(is it "
                                   "frozen\\?\\); cut power$"), 30)
        finally:
            os.kill(daemon.proc.pid, signal.SIGCONT)
        page.wait("document.getElementById('stale-all').hidden && document.getElementById('conn').textContent === 'live'", 20)
        page.wait(text_matches("job", "^none"), 20)     # the STOP queued while frozen ended the run
        lap("frozen")

        # a dead daemon: STOP is NOT confirmed, cut power
        daemon.close()
        page.click("#stop")
        page.wait(text_matches("stop-reply", "^stop NOT confirmed: the daemon did not answer \\(is it running\\?\\); "
                               "cut power$"), 20, errors=True)

        # and in a phone's width, with the longest reply in the bar: the bar wraps, the page never
        # scrolls sideways (which would carry the bar with it)
        page.ask({"viewport": [360, 640]})
        in_view(page)

        urls = page.ask({"requests": True})["requests"]
        ours = [u for u in urls if not u.startswith(other)]           # the other page's own
        assert len(ours) > 10 and all(u.startswith(base) for u in ours), [u for u in ours if not u.startswith(base)]
        lap("end")
        print("seconds since the daemon started:", laps)
    finally:
        if page is not None:
            page.close()
        daemon.close()
        foreign.shutdown()
        foreign.server_close()
