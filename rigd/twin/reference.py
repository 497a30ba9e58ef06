"""Published steady points a preset's twin is compared against (SI). Table A.1 of the
thesis (shared/reference/tether-system.md): steady tip radius at constant speed, [RA77]'s
published values and the thesis's ADAMS 5-link model, for the benchmark preset."""
from __future__ import annotations

from rigd.config import TwinConfig

INCH = 0.0254
# (omega rad/s, published tip radius in, ADAMS 5-link tip radius in or None)
_TABLE_A1_IN = [(0.0, 9.00, 9.00), (0.968, 10.04, 9.60), (1.936, 13.13, 11.83), (2.904, 16.74, 16.39),
                (3.872, 19.31, 19.46), (4.646, 21.12, 19.96), (5.808, 21.63, 19.45), (7.163, 10.30, 7.83),
                (7.356, 7.73, 7.00), (8.711, 5.15, 4.53), (10.066, 3.86, 3.68), (11.228, 3.35, None),
                (12.777, 2.83, 3.02)]
TABLE_A1 = [{"omega_rad_s": w, "published_tip_radius_m": p * INCH,
             "adams_tip_radius_m": None if a is None else a * INCH} for w, p, a in _TABLE_A1_IN]
REFERENCES = {"russell-anderson-1977": TABLE_A1, "russell-anderson-1977-physical": TABLE_A1}


def preset_of(cfg: TwinConfig | dict | None) -> str | None:
    """The preset a twin configuration is, unchanged, or None."""
    from rigd.twin.presets import load_twin_config, preset_names
    if cfg is None:
        return None
    dumped = cfg.model_dump() if isinstance(cfg, TwinConfig) else TwinConfig.model_validate(cfg).model_dump()
    for name in preset_names():
        if load_twin_config(name).model_dump() == dumped:
            return name
    return None


def reference_points(cfg, preset: str | None = None) -> list[dict]:
    """The published points for a run's twin: by the preset it names (run.json twin_preset;
    its --set overrides change the model, not the experiment), else by its configuration."""
    return REFERENCES.get(preset or preset_of(cfg) or "", [])
