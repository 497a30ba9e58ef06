"""The twin's own error, importable without loading MuJoCo (the CLI catches it)."""


class TwinUnstable(RuntimeError):
    """The physics diverged; the message says where and what to change."""


class SolverFailed(RuntimeError):
    """The steady-whirl solver found no equilibrium or could not continue; the message says
    where (rad/s)."""
