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

from rigd.child import start, stop
from rigd.config import TwinConfig
from rigd.twin.engine import Observation, TwinUnstable

START_TIMEOUT_S = 60.0       # a fresh interpreter importing MuJoCo on a loaded machine
REPLY_TIMEOUT_S = 5.0        # one tick's physics takes ~1 ms; far past that the child is gone


class TwinProcess:
    def __init__(self, cfg: TwinConfig):
        self.cfg = cfg
        self._obs: Observation | None = None
        self._start(0.0, 0.0, 0.0)

    def _start(self, t_s: float, angle: float, omega: float) -> None:
        self._conn, self._proc = start("rigd.twin.twin_process", "_serve", nice=0)
        self._conn.send(("config", self.cfg.model_dump_json(), t_s, angle, omega))
        self._time = self._answer(START_TIMEOUT_S, "start")[2]

    def _answer(self, timeout_s: float, what: str) -> tuple:
        try:
            if not self._conn.poll(timeout_s):
                raise TwinUnstable(f"the twin's process did not answer {what} in {timeout_s:g} s")
            reply = self._conn.recv()
        except (EOFError, OSError):
            code = self._proc.poll()
            raise TwinUnstable(f"the twin's process ended (exit code {code})") from None
        if reply[0] == "unstable":
            self._time = reply[2]
            raise TwinUnstable(reply[1])
        return reply

    @property
    def time(self) -> float:
        return self._time

    def advance_to(self, t_s: float, arm_angle_rad: float, omega_rad_s: float) -> int:
        try:
            self._conn.send(("advance", t_s, arm_angle_rad, omega_rad_s))
        except OSError:
            raise TwinUnstable("the twin's process is gone") from None
        _, steps, self._time, obs = self._answer(REPLY_TIMEOUT_S, "a tick")
        if obs is not None:
            self._obs = obs
        return steps

    def observe(self) -> Observation:
        """The observation that came with the last advance that stepped."""
        return self._obs

    def reset_to_rest(self, t_s: float = 0.0, arm_angle_rad: float = 0.0, omega_rad_s: float = 0.0) -> None:
        if self._proc.poll() is not None:           # it died: a fresh one, at rest
            self._conn.close()
            self._start(t_s, arm_angle_rad, omega_rad_s)
            return
        try:
            self._conn.send(("reset", t_s, arm_angle_rad, omega_rad_s))
            self._time = self._answer(REPLY_TIMEOUT_S, "a reset")[2]
        except TwinUnstable:                        # stuck: a fresh one
            self.close()
            self._start(t_s, arm_angle_rad, omega_rad_s)

    def close(self) -> None:
        self._conn.close()                          # EOF: the child ends
        stop(self._proc)


def _serve(conn) -> None:
    """The child: build the twin from the parent's config, then step it on request."""
    from rigd.twin.engine import Twin
    _, cfg_json, t_s, angle, omega = conn.recv()
    twin = Twin(TwinConfig.model_validate_json(cfg_json))
    if (t_s, angle, omega) != (0.0, 0.0, 0.0):      # a restart: at rest on the rig's clock
        twin.reset_to_rest(t_s, angle, omega)
    conn.send(("ok", 0, twin.time, None))
    while True:
        op, *args = conn.recv()
        try:
            if op == "advance":
                steps = twin.advance_to(*args)
                conn.send(("ok", steps, twin.time, twin.observe() if steps else None))
            elif op == "reset":
                twin.reset_to_rest(*args)
                conn.send(("ok", 0, twin.time, None))
        except TwinUnstable as exc:
            conn.send(("unstable", str(exc), twin.time))
