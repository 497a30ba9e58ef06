"""The thesis's experiment (chapter 5): each speed from 12 to 25 rad/s, held 25 s after it
settles. Runs unchanged against the simulated rig (--sim, virtual time) and the real one
(a running `rigd serve --port /dev/ttyACM0`).

    python examples/thesis_experiment.py --sim

The same experiment as a schedule is examples/thesis-experiment.toml (a staircase:
`rigd run examples/thesis-experiment.toml --sim`); this script shows the scripted API, one
job per step. Its segment jobs leave the motor held between them (a job's `end` defaults
to "hold"), and leaving the `with` block stops the motor.
"""
import argparse
import json

from rigd.client import Rig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sim", action="store_true", help="in-process simulated rig, virtual time")
    ap.add_argument("--socket", help="control socket of a running `rigd serve`")
    ap.add_argument("--hold-s", type=float, default=25.0)
    args = ap.parse_args()
    rows = []
    with Rig.connect(socket=args.socket, sim=args.sim) as rig:
        for speed in range(12, 26):
            settled = rig.settle(float(speed), tolerance_frac=0.005, min_s=3.0, timeout_s=60.0)
            rig.mark(f"{speed} rad/s settled")
            held = rig.hold(float(speed), args.hold_s)["segments"][0]
            rows.append({"speed_rad_s": speed, "settle_s": settled["segments"][0]["duration_s"],
                         "mean_rad_s": held["mean_rad_s"], "rms_error_rad_s": held["rms_error_rad_s"]})
            print(json.dumps(rows[-1]), flush=True)


if __name__ == "__main__":
    main()
