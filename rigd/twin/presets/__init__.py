"""Named tether presets, written in their sources' units, and the twin config loader.

A preset's own setting (links, joint kind, integrator, timestep) is its live one: the cheapest
chosen by accuracy (README, "The rig's live setting"), or for a dataset's preset the dataset's.
Its optional [accurate] table, in the preset's units, is the finer setting the live one was
judged against; `--accurate` (`rigd twin ...`) and `--twin-accurate` (`rigd run`, `rigd
serve`) merge it over the preset."""
from __future__ import annotations

from importlib import resources
from pathlib import Path

from rigd.config import ConfigError, apply_overrides, deep_merge, layer_from_toml, read_toml, validate


def preset_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files(__name__).iterdir() if p.name.endswith(".toml"))


def preset_layer(name: str, accurate: bool = False, option: str = "--accurate") -> dict:
    """The preset as an SI dict (not yet validated), at its accurate setting if asked
    (`option`: the flag that asked, for the refusal)."""
    if name not in preset_names():
        raise ConfigError(f"--preset {name}: unknown preset (known: {', '.join(preset_names())})")
    path = resources.files(__name__) / f"{name}.toml"
    with resources.as_file(path) as p:
        data = read_toml(Path(p))
    finer = data.pop("accurate", None)
    if accurate:
        if finer is None:
            advice = "; set tether.links or physics.timestep with --set" if option == "--accurate" else ""
            raise ConfigError(f"{option}: preset {name} has no accurate setting (it is a dataset's model: "
                              f"its setting is the dataset's){advice}")
        data = deep_merge(data, finer)
    return layer_from_toml(data, f"preset {name}" + (" (accurate)" if accurate else ""))


def load_twin_config(preset: str | None = None, config_file: str | Path | None = None,
                     overrides: list[str] = (), accurate: bool = False, option: str = "--accurate") -> TwinConfig:
    """Preset (at its accurate setting if asked), then a TOML file over it (with its own
    [accurate] table if asked), then --set overrides; validated at each layer.

    A config file may name its base with a top-level `preset = "..."`.
    """
    data: dict = {}
    source = "defaults"
    finer = None
    if config_file is not None:
        file_data = read_toml(Path(config_file))
        base = file_data.pop("preset", None)
        finer = file_data.pop("accurate", None)       # a copied preset's, or the file's own
        if preset is None and base is not None:
            preset = base
        if finer is not None and not isinstance(finer, dict):
            raise ConfigError(f"{config_file}: accurate: must be a table of the keys it sets, like "
                              f"[accurate] tether.links = 116")
    if accurate and preset is None and finer is None:
        raise ConfigError(f"{option}: the accurate setting is a preset's or a config file's [accurate] table: "
                          "give --preset NAME, or a config file naming its `preset` or carrying the table")
    if preset is not None:
        # the file's own table, where it has one, says it all
        data = preset_layer(preset, accurate and finer is None, option)
        source = f"preset {preset}"
        validate(data, source)
    if config_file is not None:
        if accurate and finer is not None:
            file_data = deep_merge(file_data, finer)
        data = deep_merge(data, layer_from_toml(file_data, str(config_file)))
        source = str(config_file)
        validate(data, source)
    if preset is None and config_file is None:
        raise ConfigError("give --preset NAME or --config FILE.toml")
    return apply_overrides(data, list(overrides)) if overrides else validate(data, source)
