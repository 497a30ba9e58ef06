"""Issue 23 item 8, the smaller items of problem 10, one test each: the dry run refuses what
the run refuses, naming the staircase's stair; the report tells a staircase in words;
`set-speed --duration` says whether its mean is a settled one; a firmware mismatch right
after `rigd flash` advises what fixes it; the daemon's refusals name the CLI's commands."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from daemon_support import served_daemon
from fil_support import ServedDevice

from rigd.client import Rig, RigError
from rigd.control.loop import LoopSettings
from rigd.control.model import MotorModel
from rigd.sim_command import make_device
from sim.plant import MotorParams

ROOT = Path(__file__).resolve().parents[1]

# the thesis's staircase taken to 40 rad/s, with no max_speed_rad_s of its own (60 then)
STAIRS_TO_40 = """name = "to 40"
[[segment]]
kind = "staircase"
from = 12
to = 40
step = 1
segment = [
  { kind = "settle", tolerance_frac = 0.005, min_s = 3, timeout_s = 60 },
  { kind = "hold", duration_s = 25 },
]
"""


def rigd(*args, timeout=60, env=None):
    return subprocess.run([sys.executable, "-m", "rigd.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env)


def one_error(r) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, r.stderr
    return lines[0]


# ---------------------------------------------------------------- a. the dry run's limits
def test_the_dry_run_refuses_what_the_run_refuses_naming_the_stair(tmp_path):
    """Before: `--dry-run` listed the 58 segments up to 40 rad/s and exited 0; the run then
    refused "segment 1.1 (settle): speed_rad_s: 31.0 exceeds control.max_speed_rad_s 30"."""
    f = tmp_path / "to40.toml"
    f.write_text(STAIRS_TO_40)
    dry = one_error(rigd("run", f, "--dry-run"))
    run = one_error(rigd("run", f, "--sim", "--no-record"))
    assert dry == run                                       # the same refusal, in the same line
    assert "segment 1 (staircase), stair 20 of 29 (31 rad/s), body segment 1 (settle; 1.1#20 in the dry run)" \
        in dry and "exceeds control.max_speed_rad_s 30" in dry, dry
    # the limit is the config's: --set raises it for the dry run as for the run
    assert rigd("run", f, "--dry-run", "--set", "control.max_speed_rad_s=45").returncode == 0
    # the schedule's own max_speed_rad_s names the stair the same way (checked as it loads)
    f.write_text(STAIRS_TO_40.replace('name = "to 40"', 'name = "to 40"\nmax_speed_rad_s = 25'))
    line = one_error(rigd("run", f, "--dry-run", "--set", "control.max_speed_rad_s=45"))
    assert "stair 15 of 29 (26 rad/s), body segment 1 (settle; 1.1#15 in the dry run)" in line
    assert "exceeds max_speed_rad_s 25" in line
    # an rpm staircase in a repeat: the stair as the file wrote it, and the pass
    from rigd.schedule.model import load_text
    s = load_text('name = "r"\nunits = "rpm"\n[[segment]]\nkind = "repeat"\ncount = 3\nsegment = [\n'
                  '  { kind = "hold", speed = 60, duration_s = 1 },\n'
                  '  { kind = "staircase", from = 100, to = 400, step = 100, segment = [\n'
                  '    { kind = "ramp", to = 10, duration_s = 1 }, { kind = "hold", duration_s = 1 } ] },\n]\n')
    assert s.first_speed_above(30.0) == ("segment 1 (repeat), pass 1 of 3, body segment 2 (staircase), "
                                         "stair 3 of 4 (300 rpm), body segment 2 (hold; 1.2.2#3 in the dry run): "
                                         "speed (the stair's): 31.4159")


# ---------------------------------------------------------------- b. the report's schedule
def test_the_report_tells_a_staircase_in_words():
    """Before: the schedule table's `segment` cell was the body's JSON, nulls and all
    ("[{"note": null, "abort": null, "kind": "settle", "speed_rad_s": null, ..."."""
    from rigd.plots.run_data import RunData
    from rigd.report import facts, page
    from rigd.schedule.model import load_schedule
    dumped = load_schedule(ROOT / "examples" / "thesis-experiment.toml").model_dump()
    top, cols, rows = facts.schedule({"schedule": dumped})
    assert "segment" not in cols and cols[-1] == "in words"
    cells = [c for r in rows for c in r] + [v for _, v in top]
    assert not any("null" in c or "{\"" in c for c in cells), cells
    assert rows[0][-1] == ("staircase from 12 rad/s to 25 rad/s in steps of 1 rad/s; at each stair: "
                           "1. settle at the stair's speed within 0.5 % for 3 s (at most 60 s); "
                           "2. hold the stair's speed for 25 s; 3. mark '{speed} rad/s held'")
    html = page._what_ran(facts.Run(RunData(Path("unused"), {"schedule": dumped}, []), None, False), 1)
    table = html[html.index('id="schedule-1"'):]
    table = table[:table.index("</table>")]
    assert "null" not in table and "at each stair: 1. settle" in table.replace("&#x27;", "'")
    # a repeat's abort and a pause, and a speeds list, in words as well
    from rigd.schedule.model import load_text
    s = load_text('name = "w"\n[abort]\nspeed_error = 2\nmax_time_s = 100\n'
                  '[[segment]]\nkind = "repeat"\ncount = 2\nabort = { tip_radius_m = [0.1, 0.3], for_s = 2 }\n'
                  'segment = [{ kind = "ramp", to = 5, rate = 1 }, { kind = "pause", text = "swap", stop = true }]\n'
                  '[[segment]]\nkind = "staircase"\nspeeds = [3, 4]\nsegment = [{ kind = "step", duration_s = 2 }]\n')
    top, cols, rows = facts.schedule({"schedule": s.model_dump()})
    assert dict(top)["abort"] == "abort if |speed - setpoint| > 2 rad/s for 1 s or the run's elapsed time past 100 s"
    assert rows[0][-1] == ("repeat 2 times: 1. ramp to 5 rad/s at 1 rad/s^2; 2. pause for the operator ('swap'); "
                           "the motor stopped meanwhile (abort if tip radius outside 0.1..0.3 m for 2 s)")
    assert rows[1][-1] == "staircase at 2 speeds: 3, 4 rad/s; at each stair: 1. step to the stair's speed, then 2 s"
    assert not any("null" in c for r in rows for c in r)


# ---------------------------------------------------------------- c. set-speed's mean
@pytest.fixture
def sim_daemon(tmp_path):
    d = tmp_path / "d"
    d.mkdir(mode=0o700)
    sock = d / "rigd.sock"
    proc = subprocess.Popen([sys.executable, "-m", "rigd.cli", "serve", "--sim", "--speedup", "20", "--no-record",
                             "--socket", sock], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not sock.exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.1)
        yield sock
    finally:
        proc.terminate()
        proc.communicate(timeout=30)


def test_set_speed_with_a_duration_says_whether_its_mean_is_settled(sim_daemon):
    """Before: "held 14.000 rad/s (133.7 rpm) for 3 s (mean 11.014 rad/s (105.2 rpm))": the
    3 s are mostly the slew from rest, and the mean said nothing of it."""
    r = rigd("set-speed", "14", "--duration", "3", "--socket", sim_daemon)
    assert r.returncode == 0 and r.stdout.count("\n") == 1, (r.stdout, r.stderr)
    assert r.stdout.startswith("held 14.000 rad/s (133.7 rpm) for 3 s: not settled in 3 s"), r.stdout
    assert "no settled mean" in r.stdout and "the slew included" in r.stdout
    reply = json.loads(rigd("set-speed", "14", "--duration", "10", "--socket", sim_daemon, "--json").stdout)
    seg = reply["segments"][-1]
    assert seg["settle_s"] is not None                      # 10 s settle: the mean is after it
    r = rigd("set-speed", "14", "--duration", "10", "--socket", sim_daemon)
    assert r.returncode == 0
    assert r.stdout.startswith("held 14.000 rad/s (133.7 rpm) for 10 s: settled in "), r.stdout
    mean = float(r.stdout.split("then mean ")[1].split()[0])
    assert abs(mean - 14.0) < 0.1 and "slew" not in r.stdout


# ---------------------------------------------------------------- d. a mismatch after flashing
FAKE_AVRDUDE = "#!/bin/sh\nprintf '%s\\n' 'avrdude: 7888 bytes of flash verified' >&2\nexit 0\n"


def test_a_firmware_mismatch_after_rigd_flash_advises_what_fixes_it(tmp_path):
    """Before: "flashed, but PORT: firmware 0.1.0 is not accepted (...): reflash with `make -C
    firmware flash`", right after a flash had done just that."""
    from rigd.flash import FlashError, confirm
    from rigd.link.link import FirmwareMismatch
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "avrdude").write_text(FAKE_AVRDUDE)
    (bin_dir / "avrdude").chmod(0o755)
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    env.pop("RIGD_PORTS", None)
    old = ServedDevice(make_device(False, firmware_version="0.1.0")[0], tmp_path / "old")
    try:
        # --hex of a firmware this rigd does not accept: one line, and not "reflash with make"
        hex_file = tmp_path / "other.hex"
        hex_file.write_text(":00000001FF\n")
        r = rigd("flash", "--port", tmp_path / "old", "--hex", hex_file, timeout=120, env=env)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        errors = [line for line in r.stderr.splitlines() if line.startswith("rigd: error:")]
        assert len(errors) == 1, r.stderr
        assert "make -C firmware" not in errors[0] and "reflash" not in errors[0], errors[0]
        assert "the board answers firmware 0.1.0" in errors[0] and "that HEX is not this rigd's firmware" in errors[0]
        # the image built from firmware/ was 0.2.0, the board still answers its old 0.1.0: the
        # write went elsewhere (or not at all)
        with pytest.raises(FlashError) as exc:
            confirm(str(tmp_path / "old"), ((0, 2, 0), 2), 5.0)
        line = str(exc.value)
        assert "make -C firmware" not in line and "reflash" not in line, line
        assert "but the board answers 0.1.0" in line and "is this the board avrdude wrote to?" in line
        assert "rigd link list" in line and "this rigd accepts firmware 0.2 or newer" in line
        # the board answers what was flashed, and this rigd does not take it: rigd is not the
        # firmware source's
        with pytest.raises(FlashError) as exc:
            confirm(str(tmp_path / "old"), ((0, 1, 0), 2), 5.0)
        assert "install rigd from the same checkout" in str(exc.value) and "make -C" not in str(exc.value)
        # outside rigd flash (run, serve, doctor), the fix is rigd flash, not make
        from rigd.config import LinkConfig
        from rigd.link.link import RigLink
        with pytest.raises(FirmwareMismatch, match=r"reflash it with `rigd flash --port .*old`"):
            RigLink(LinkConfig(port=str(tmp_path / "old"), heartbeat_timeout_s=5.0)).open()
    finally:
        old.close()


# ---------------------------------------------------------------- e. the commands refusals name
def test_the_daemons_refusals_name_the_commands_a_person_types(tmp_path):
    """Before: "hold: e-stop latched: clear_estop, then arm", "arm: e-stop latched: clear_estop
    first", "tripped (...): send arm to re-arm": the protocol's names, where `rigd status` says
    `rigd clear-estop`."""
    settings = LoopSettings(model=MotorModel.from_plant_params(MotorParams()), max_speed_rad_s=20.0)
    with served_daemon(tmp_path, settings) as (path, service, device):
        rig = Rig.connect(socket=path)
        assert rig.estop()["ok"]
        with pytest.raises(RigError) as exc:
            rig.hold(5.0, 1.0)
        assert "e-stop latched: `rigd clear-estop` (clear_estop), then `rigd arm` (arm)" in str(exc.value)
        with pytest.raises(RigError) as exc:
            rig.arm()
        assert "`rigd clear-estop` (clear_estop) first" in str(exc.value)
        assert rig.clear_estop()["ok"]
        with pytest.raises(RigError) as exc:                # cleared: nothing moves until arm
            rig.hold(5.0, 1.0)
        assert "tripped (e-stop cleared): re-arm with `rigd arm` (arm)" in str(exc.value)
        assert rig.arm()["ok"]
        rig.stop()
