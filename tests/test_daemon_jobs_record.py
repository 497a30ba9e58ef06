"""Issue 22 item 4: a job a trip or an abort cuts does not cost the experiment: the reply,
the client's last lines and the daemon's run folder (run.json `jobs`) say which segment was
cut and how many finished, so the schedule can be resumed from it."""
from __future__ import annotations

import json

from rigd.control.loop import LoopSettings
from rigd.control.model import MotorModel
from rigd.record.run_folder import RunFolder
from rigd.service.recorded import RecordedRun
from rigd.service.runner import SimSession
from rigd.service.scheduler import RigService
from rigd.sim_command import make_device
from sim.plant import MotorParams

# the abort fires 6 s into the run: in the second segment, a hold of 10 s
SCHEDULE = """name = "cut"
[abort]
max_time_s = 6
[[segment]]
kind = "ramp"
to_rad_s = 8
duration_s = 2
[[segment]]
kind = "hold"
speed_rad_s = 8
duration_s = 10
[[segment]]
kind = "hold"
speed_rad_s = 10
duration_s = 2
"""


def test_an_aborted_job_names_the_segment_it_cut_in_the_reply_and_the_run_folder(tmp_path):
    folder = RunFolder(tmp_path / "runs", "daemon", {"bench": "jobs"})
    device, _ = make_device(False)
    session = SimSession(device, tlog=folder.tlog)
    recorded = RecordedRun(folder, None, None, link_summary=session.link.summary)
    service = RigService(session, LoopSettings(model=MotorModel.from_plant_params(MotorParams())),
                         recorded, threaded=False)
    reply = service.handle({"cmd": "run", "schedule": SCHEDULE})
    assert not reply["ok"] and reply["status"] == "aborted" and reply["stop_confirmed"] is True, reply
    assert reply["cut_segment"] == {"index": 1, "segment": "2", "kind": "hold", "of": 3}
    assert len(reply["segments"]) == 1
    done = service.handle({"cmd": "hold", "speed_rad_s": 5.0, "duration_s": 0.5})
    assert done["ok"], done
    recorded.close("test over")
    jobs = json.loads((folder.path / "run.json").read_text())["jobs"]
    assert [j["job"] for j in jobs] == ["run", "hold"]
    assert jobs[0]["status"] == "aborted" and jobs[0]["cut_segment"]["segment"] == "2"
    assert jobs[0]["segments_finished"] == 1 and "max_time_s" in jobs[0]["ended"]
    assert jobs[1]["status"] == "completed" and "cut_segment" not in jobs[1]
    assert "tick_lateness" not in jobs[0]             # virtual time: nothing is ever late
