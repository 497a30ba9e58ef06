"""The lockstep twin's physics in a process of its own (real time only).

Why (issue 22 item 3): beside busy loops, py-spy --gil put the twin's work in ~24 % of the
samples of rigd's interpreter lock, which the control loop and the link reader need every
10 ms. Here the MuJoCo stepping and the observation are the child's; rigd's twin worker
thread (rigd.twin.lockstep) waits on a socket for them with the lock released, and what
crosses per tick is a few floats one way and an Observation (~2 KB) back.

`TwinProcess` has Twin's lockstep interface (time, advance_to, observe, reset_to_rest, cfg,
close), so LockstepTwin cannot tell them apart; advance_to is one round trip that also
brings the observation. A child that diverges answers TwinUnstable (the lockstep twin
restarts it at rest, as in-process); a child that dies or stops answering is TwinUnstable
too, and the restart then starts a fresh child. Virtual time keeps the twin in process:
there nothing is late, and a round trip per tick would only slow the run.
"""
from __future__ import annotations

import time

from rigd.child import start, stop
from rigd.config import TwinConfig
from rigd.twin.engine import Observation, TwinUnstable

START_TIMEOUT_S = 60.0       # a fresh interpreter importing MuJoCo on a loaded machine
REPLY_TIMEOUT_S = 2.0        # one tick's physics takes 1-3 ms; far past that the child is stuck


class TwinProcess:
    def __init__(self, cfg: TwinConfig):
        self.cfg = cfg
        self._obs: Observation | None = None
        self._seq = 0                           # each request's number; its reply carries it
        self._start(0.0, 0.0, 0.0)

    def _start(self, t_s: float, angle: float, omega: float) -> None:
        self._conn, self._proc = start("rigd.twin.twin_process", "_serve", nice=0)
        self._time = self._ask(("config", self.cfg.model_dump_json(), t_s, angle, omega), START_TIMEOUT_S,
                               "its start")[2]

    def _ask(self, request: tuple, timeout_s: float, what: str) -> tuple:
        """One request and its reply (a late reply to an earlier request is passed over);
        TwinUnstable for anything but an answer."""
        self._seq += 1
        try:
            self._conn.send((self._seq, *request))
            deadline = time.monotonic() + timeout_s
            while True:
                if not self._conn.poll(max(deadline - time.monotonic(), 0.0)):
                    raise TwinUnstable(f"the twin's process did not answer {what} in {timeout_s:g} s")
                seq, *reply = self._conn.recv()
                if seq == self._seq:
                    break
        except (EOFError, OSError):
            try:
                code = self._proc.wait(0.5)
            except Exception:
                code = None
            raise TwinUnstable(f"the twin's process ended (exit code {code})") from None
        if reply[0] == "unstable":
            self._time = reply[2]
            raise TwinUnstable(reply[1])
        return tuple(reply)

    @property
    def time(self) -> float:
        return self._time

    def advance_to(self, t_s: float, arm_angle_rad: float, omega_rad_s: float) -> int:
        _, steps, self._time, obs = self._ask(("advance", t_s, arm_angle_rad, omega_rad_s), REPLY_TIMEOUT_S,
                                              "a tick")
        if obs is not None:
            self._obs = obs
        return steps

    def observe(self) -> Observation:
        """The observation that came with the last advance that stepped."""
        return self._obs

    def reset_to_rest(self, t_s: float = 0.0, arm_angle_rad: float = 0.0, omega_rad_s: float = 0.0) -> None:
        """At rest on the rig's clock: in the same child when it answers, else in a fresh one
        (a dead or stuck child is ended first). TwinUnstable when no child can be had."""
        if self._proc.poll() is None:
            try:
                self._time = self._ask(("reset", t_s, arm_angle_rad, omega_rad_s), REPLY_TIMEOUT_S, "a reset")[2]
                return
            except TwinUnstable:
                pass
        self.close(timeout_s=0.2)                   # dead or stuck: no waiting on it
        self._start(t_s, arm_angle_rad, omega_rad_s)

    def close(self, timeout_s: float = 5.0) -> None:
        self._conn.close()                          # EOF: the child ends
        stop(self._proc, timeout_s)


def _serve(conn) -> None:
    """The child: build the twin from the parent's config, then step it on request; every
    reply carries its request's number. Ends on EOF (rigd closed its end, or is gone)."""
    from rigd.twin.engine import Twin
    seq, _, cfg_json, t_s, angle, omega = conn.recv()
    twin = Twin(TwinConfig.model_validate_json(cfg_json))
    if (t_s, angle, omega) != (0.0, 0.0, 0.0):      # a restart: at rest on the rig's clock
        twin.reset_to_rest(t_s, angle, omega)
    conn.send((seq, "ok", 0, twin.time, None))
    while True:
        seq, op, *args = conn.recv()
        try:
            if op == "advance":
                steps = twin.advance_to(*args)
                conn.send((seq, "ok", steps, twin.time, twin.observe() if steps else None))
            elif op == "reset":
                twin.reset_to_rest(*args)
                conn.send((seq, "ok", 0, twin.time, None))
        except TwinUnstable as exc:
            conn.send((seq, "unstable", str(exc), twin.time))
        except Exception as exc:                    # a bug: said, never a silent death
            conn.send((seq, "unstable", f"the twin's process: {type(exc).__name__}: {exc}", twin.time))
