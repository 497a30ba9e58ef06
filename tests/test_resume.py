"""Issue 23, item 2: a trip no longer loses the experiment. `rigd run SCHEDULE --from SEGMENT`
starts part-way; `--resume RUN` continues after the last segment that run folder completed,
standalone and on the daemon. Before: neither option existed; the thesis re-run after a trip
at the 22 rad/s stair cost 6 min 45 s.

A resumed segment starts from the setpoint it would have started from (a lead-in settles
there first), so its figures are what they would have been; its index is the schedule's."""
import json
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from test_realtime_daemon import RIGD, bench, wait_for  # noqa: F401  (the sim + serve fixture)
from test_report import cell

THREE = """name = "three holds"
[[segment]]
kind = "hold"
speed_rad_s = 6
duration_s = {d}
[[segment]]
kind = "hold"
speed_rad_s = 8
duration_s = {d}
[[segment]]
kind = "hold"
speed_rad_s = 10
duration_s = {d}
"""


def rigd(*args, timeout=120):
    return subprocess.run([*RIGD, *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def meta(run_dir) -> dict:
    return json.loads((Path(run_dir) / "run.json").read_text())


def only_run(root: Path, exclude=()) -> Path:
    (found,) = [p for p in root.iterdir() if p.is_dir() and p not in exclude]
    return found


def test_a_tripped_standalone_run_resumes_at_the_segment_it_cut(tmp_path):
    f = tmp_path / "three.toml"
    f.write_text(THREE.format(d=3))
    runs = tmp_path / "runs"
    common = ("--sim", "--speedup", "max", "--runs-dir", runs, "--twin-preset", "none", "--json")
    # the tach goes at 4.5 s of device time for 5 s: "tach lost" in segment 2 or 3
    first = rigd("run", f, *common, "--fault", "tach-dropout=4.5:5")
    assert first.returncode == 3, first.stderr
    cut = json.loads(first.stdout)["cut_segment"]
    tripped = only_run(runs)
    again = rigd("run", f, *common, "--resume", tripped.name)
    assert again.returncode == 0, again.stderr
    segs = json.loads(again.stdout)["segments"]
    # the segment the trip cut and those after it, with the schedule's own indices
    assert [s["segment"] for s in segs] == [str(i + 1) for i in range(cut["index"], 3)]
    assert [s["index"] for s in segs] == list(range(cut["index"], 3))
    # the lead-in settled at the setpoint the cut segment starts from (the one before it)
    before = [6.0, 8.0][cut["index"] - 1]
    out = json.loads(again.stdout)
    assert out["lead_in"]["setpoint_rad_s"] == before and out["lead_in"]["settled"]
    assert f"lead-in: settled at {before:g} rad/s" in again.stderr
    # a hold that starts from its neighbour's speed: its mean as in an uncut run
    first_resumed = segs[0]
    assert first_resumed["mean_rad_s"] == pytest.approx(first_resumed["setpoint_rad_s"], rel=0.003)
    resumed = only_run(runs, exclude=(tripped,))
    assert meta(resumed)["resumed"] == {"from_run": str(tripped), "from_segment": cut["segment"],
                                        "from_index": cut["index"]}
    # its report joins the parts: the rows the tripped run finished, marked with its folder,
    # then this run's, one row per schedule segment
    from test_report import Page
    out_html = tmp_path / "report.html"
    rep = rigd("report", resumed, "-o", out_html, "--no-branch", timeout=300)
    assert rep.returncode == 0, rep.stderr
    page = Page(out_html.read_text())
    rows = page.segment_rows("segments")
    assert [cell(r, "segment")["text"] for r in rows] == ["1", "2", "3"]
    assert [cell(r, "run")["text"] for r in rows] == [tripped.name] * cut["index"] + ["this run"] * (3 - cut["index"])
    assert f"This run resumed {tripped.name} at segment {cut['segment']}" in page.text
    # latest: the newest run of this schedule (another schedule's newer run is passed over)
    other = tmp_path / "other.toml"
    other.write_text(THREE.format(d=1).replace("three holds", "other"))
    assert rigd("run", other, *common).returncode == 0
    # the resumed run completed: nothing left to resume; an edited schedule is refused
    done = rigd("run", f, *common, "--resume", "latest")
    assert done.returncode == 2 and "completed: nothing to resume" in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    # a run that never ended (killed: run.json still "running", no segments) is refused, not
    # silently restarted from its first segment
    import shutil
    killed = tmp_path / "killed"
    shutil.copytree(tripped, killed)
    m = meta(killed)
    m.update(status="running", segments=[], cut_segment=None)
    (killed / "run.json").write_text(json.dumps(m))
    k = rigd("run", f, *common, "--resume", killed)
    assert k.returncode == 2 and "did not end (killed?)" in k.stderr and len(k.stderr.strip().splitlines()) == 1
    f.write_text(THREE.format(d=4))
    edited = rigd("run", f, *common, "--resume", tripped.name)
    assert edited.returncode == 2 and "not this 'three holds' as it is now" in edited.stderr, edited.stderr
    assert "--from SEGMENT" in edited.stderr and len(edited.stderr.strip().splitlines()) == 1


def test_from_a_segment_and_its_errors(tmp_path):
    f = tmp_path / "three.toml"
    f.write_text(THREE.format(d=6))       # long enough for a mean of several revolutions
    p = rigd("run", f, "--sim", "--speedup", "max", "--no-record", "--json", "--from", "2")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert [s["segment"] for s in out["segments"]] == ["2", "3"] and out["lead_in"]["setpoint_rad_s"] == 6.0
    # its figures as in the whole run (a step from 6 rad/s, not from rest)
    whole = json.loads(rigd("run", f, "--sim", "--speedup", "max", "--no-record", "--json").stdout)["segments"]
    for part, full in zip(out["segments"], whole[1:]):
        assert part["mean_rad_s"] == pytest.approx(full["mean_rad_s"], rel=0.003), (part, full)
        assert part["mean_rad_s"] == pytest.approx(part["setpoint_rad_s"], rel=0.003), part
    for args, words in [(("--from", "7"), "--from 7: "), (("--from", "1", "--resume", "latest"), "give one"),
                        (("--resume", ""), "--resume: empty"), (("--from", " "), "--from: empty")]:
        bad = rigd("run", f, "--sim", "--no-record", *args)
        assert bad.returncode == 2 and words in bad.stderr and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert "its segments: 1, 2, 3" in rigd("run", f, "--sim", "--no-record", "--from", "7").stderr
    # from the first segment: no lead-in (it starts from rest anyway)
    p = rigd("run", f, "--sim", "--speedup", "max", "--no-record", "--json", "--from", "1")
    assert p.returncode == 0 and "lead_in" not in json.loads(p.stdout)


def test_a_daemon_run_cut_by_a_stop_resumes_on_the_daemon_in_real_time(bench, tmp_path):
    """Through the pty: `rigd serve` records its session; a stop cuts the schedule in segment
    2; `rigd run FILE --resume SESSION` hands the rest to the daemon, which settles at 6 rad/s
    (where segment 2 starts) and runs segments 2 and 3."""
    from rigd.service.servers import Client
    bench.sim()
    bench.serve(record=True)
    text = THREE.format(d=1.5)
    client, events, out = Client(bench.sock), [], {}

    def on_progress(event):
        events.append(event)
        if event.get("event") == "start" and event["index"] == 1:   # segment 2 under way: cut it
            threading.Timer(0.3, lambda: Client(bench.sock).call("stop")).start()
    t = threading.Thread(target=lambda: out.update(client.call("run", schedule=text, on_progress=on_progress)))
    t.start()
    t.join(60)
    assert not out["ok"] and out["status"] == "interrupted" and out["cut_segment"]["segment"] == "2", out
    session = only_run(bench.tmp / "runs")
    wait_for(lambda: any(j.get("cut_segment") for j in meta(session).get("jobs", [])), 10, "the job in run.json")
    f = tmp_path / "three.toml"
    f.write_text(text)
    # `latest` handed to the daemon: the newest run of this schedule where the daemon records
    # (its status' run_folder), not under this client's default --runs-dir
    p = rigd("run", f, "--socket", bench.sock, "--resume", "latest", "--json", timeout=60)
    assert p.returncode == 0, p.stderr
    reply = json.loads(p.stdout)
    assert [s["segment"] for s in reply["segments"]] == ["2", "3"]
    assert reply["lead_in"]["setpoint_rad_s"] == 6.0 and reply["lead_in"]["settled"]
    assert "resuming from segment 2 (hold), which it cut" in p.stderr
    # the session's record says where this job started, for the next resume and the report
    last = meta(session)["jobs"][-1]
    assert last["status"] == "completed" and last["schedule"]["from_index"] == 1
    assert last["schedule"]["name"] == "three holds"
    client.close()


def test_a_daemon_refuses_a_segment_its_schedule_lacks_in_one_line(bench, tmp_path):
    from rigd.service.servers import Client
    bench.sim()
    bench.serve()
    c = Client(bench.sock)
    reply = c.call("run", schedule=THREE.format(d=1), from_segment="9")
    assert not reply["ok"] and reply["error"].startswith("run: from_segment 9: no segment 9 in the schedule")
    assert not c.call("status")["armed"]                     # nothing moved
    c.close()


def test_the_python_client_resumes_and_hears_progress_in_process():
    """rigd.client: Rig.run(..., on_progress=, from_segment=) on the in-process rig."""
    from rigd.client import Rig
    events = []
    with Rig.connect(sim=True) as rig:
        reply = rig.run(THREE.format(d=2), on_progress=events.append, from_segment="3")
    assert [s["segment"] for s in reply["segments"]] == ["3"] and reply["lead_in"]["setpoint_rad_s"] == 8.0
    assert [e["event"] for e in events] == ["lead_in", "start", "segment"]
