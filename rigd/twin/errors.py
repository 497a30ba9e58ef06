"""The twin's own error, importable without loading MuJoCo (the CLI catches it)."""


class TwinUnstable(RuntimeError):
    """The physics diverged; the message says where and what to change."""
