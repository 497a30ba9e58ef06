"""The twin's own error, importable without loading MuJoCo (the CLI catches it)."""


class TwinUnstable(RuntimeError):
    """The physics diverged; the message says where and what to change."""


class SolverFailed(RuntimeError):
    """The steady-whirl solver found no equilibrium or could not continue; the message says
    where (rad/s). `hint`: what the command that asked can change, said after it in
    brackets; a caller whose command has other options re-raises with its own."""

    def __init__(self, where: str, hint: str | None = None):
        super().__init__(where)
        self.where, self.hint = where, hint

    def __str__(self) -> str:
        return f"{self.where} ({self.hint})" if self.hint else self.where
