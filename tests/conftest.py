import os
import tempfile

import pytest

from rigd import _sim_import
from rigd.twin.presets import load_twin_config

_sim_import.ensure()          # `sim` as rigd's simulated rigs, however pytest was started

INCH = 0.0254

# the host's e-stop latch (rigd.service.estop_latch) lives under $XDG_STATE_HOME: the suite's
# own, so that a test's e-stop never reaches the user's rig nor another test run
os.environ["XDG_STATE_HOME"] = tempfile.mkdtemp(prefix="rigd-test-state-")


@pytest.fixture(scope="session")
def benchmark_cfg():
    return load_twin_config("russell-anderson-1977")


@pytest.fixture(autouse=True)
def _normal_priority_after():
    """A test that drove a real-time session on its own thread and failed before closing it
    must not leave that thread at real-time priority for the tests after it (rigd.realtime)."""
    yield
    from rigd import realtime
    realtime.restore()
