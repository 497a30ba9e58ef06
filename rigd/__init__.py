"""rigd: bench-rig controller and live MuJoCo digital twin for a towed tether."""
__version__ = "0.1.0"
