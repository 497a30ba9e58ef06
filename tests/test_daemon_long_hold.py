"""Issue 22 item 1: a long-lived daemon holds as well in its second hour as in its first.

The soak (bench/bench_soak.py, 45-minute jobs an hour apart) once measured the 12 rad/s
hold's true RMS at 5.98e-4 rad/s in hour 1 and 7.3e-3 to 9.0e-3 from hour 2 on. Cause: each
job re-arms the loop, and the first tach edge after an arm carries a period that spans the
idle time before it (the motor stood still): taken as a speed it dragged the observer's
load estimate, and the 12 rad/s hold that followed never recovered its accuracy (fixed by
7154f38: that edge only resyncs). Reproduced here as the soak has it, in virtual time: one
job, a stop, the daemon idle for 2 minutes of device time, the same job again. At 7154f38^
the second job's hold is 1.30e-2 rad/s against 1.26e-3 for the first (10.3x, the soak's
rise); at 7154f38 and since, 1.28e-3 (1.02x).
"""
from __future__ import annotations

from rigd.control.loop import LoopSettings
from rigd.control.model import MotorModel
from rigd.service.runner import SimSession
from rigd.service.scheduler import RigService
from rigd.sim_command import make_device
from sim.plant import MotorParams

JOB = """name = "soak job"
max_speed_rad_s = 30
[[segment]]
kind = "ramp"
to_rad_s = 12
duration_s = 5
[[segment]]
kind = "hold"
speed_rad_s = 12
duration_s = 120
[[segment]]
kind = "ramp"
to_rad_s = 25
duration_s = 5
[[segment]]
kind = "hold"
speed_rad_s = 25
duration_s = 30
"""


def test_the_second_job_after_a_long_idle_holds_as_well_as_the_first():
    device, _ = make_device(False)
    service = RigService(SimSession(device), LoopSettings(model=MotorModel.from_plant_params(MotorParams())),
                         threaded=False)
    holds = []
    for job in range(2):
        reply = service.handle({"cmd": "run", "schedule": JOB})
        assert reply["ok"], reply
        holds.append(reply["segments"][1]["true_rms_error_rad_s"])
        assert service.handle({"cmd": "stop"})["ok"]
        t0 = device.time_s
        while device.time_s - t0 < 2 * 60:           # idle, as between the soak's jobs
            service.loop.idle()
    print(f"12 rad/s hold true RMS: first job {holds[0]:.3e}, second {holds[1]:.3e} rad/s "
          f"({holds[1] / holds[0]:.2f}x)")
    assert holds[1] <= 1.5 * holds[0]
    assert holds[0] <= 1.4e-3                       # 1.26e-3 measured (120 s, its settling too)
