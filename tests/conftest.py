import pytest

from rigd.twin.presets import load_twin_config

INCH = 0.0254


@pytest.fixture(scope="session")
def benchmark_cfg():
    return load_twin_config("russell-anderson-1977")
