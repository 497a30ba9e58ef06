"""Named tether presets, written in their sources' units, and the twin config loader."""
from __future__ import annotations

from importlib import resources
from pathlib import Path

from pydantic import ValidationError

from rigd.config import (ConfigError, TwinConfig, apply_override, deep_merge, format_validation_error,
                         layer_from_toml, read_toml, validate)


def preset_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files(__name__).iterdir() if p.name.endswith(".toml"))


def preset_layer(name: str) -> dict:
    """The preset as an SI dict (not yet validated)."""
    if name not in preset_names():
        raise ConfigError(f"--preset {name}: unknown preset (known: {', '.join(preset_names())})")
    path = resources.files(__name__) / f"{name}.toml"
    with resources.as_file(path) as p:
        return layer_from_toml(read_toml(Path(p)), f"preset {name}")


def load_twin_config(preset: str | None = None, config_file: str | Path | None = None,
                     overrides: list[str] = ()) -> TwinConfig:
    """Preset, then a TOML file over it, then --set overrides; validated at each layer.

    A config file may name its base with a top-level `preset = "..."`.
    """
    data: dict = {}
    source = "defaults"
    if config_file is not None:
        file_data = read_toml(Path(config_file))
        base = file_data.pop("preset", None)
        if preset is None and base is not None:
            preset = base
    if preset is not None:
        data = preset_layer(preset)
        source = f"preset {preset}"
        validate(data, source)
    if config_file is not None:
        data = deep_merge(data, layer_from_toml(file_data, str(config_file)))
        source = str(config_file)
        validate(data, source)
    if preset is None and config_file is None:
        raise ConfigError("give --preset NAME or --config FILE.toml")
    # every --set applied before the one validation, so their order does not matter (a law
    # and the model it needs, a drogue's mass and diameter, links and a per-joint list)
    for assignment in overrides:
        data = apply_override(data, assignment)
    if not overrides:
        return validate(data, source)
    try:
        return TwinConfig.model_validate(data)
    except ValidationError as exc:
        # name the --set options a problem is about (their key on the problem's path)
        locs = [".".join(str(p) for p in e["loc"]) for e in exc.errors()]
        keys = {a: a.split("=", 1)[0].strip() for a in overrides}
        culprits = [a for a, k in keys.items() if any(k.startswith(loc) or loc.startswith(k) for loc in locs)]
        raise ConfigError(format_validation_error(exc, " ".join(f"--set {a}" for a in culprits or overrides),
                                                  TwinConfig)) from None
