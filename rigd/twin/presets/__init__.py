"""Named tether presets, written in their sources' units, and the twin config loader."""
from __future__ import annotations

from importlib import resources
from pathlib import Path

from rigd.config import ConfigError, apply_overrides, deep_merge, layer_from_toml, read_toml, validate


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
    return apply_overrides(data, list(overrides)) if overrides else validate(data, source)
