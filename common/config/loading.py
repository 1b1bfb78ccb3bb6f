"""Reading, overriding and writing the configuration: YAML presets, ``key=value``
overrides and ``--help``. Unknown keys fail and list the valid ones."""

from __future__ import annotations

import dataclasses
import io
from dataclasses import fields, is_dataclass, replace
from pathlib import Path
from typing import Any, get_type_hints

import yaml

from common.config.schema import Config, ConfigError
from common.flags import field_docs, parse_value


def flat_keys(cls: type = Config, prefix: str = "") -> dict[str, tuple[Any, str]]:
    """All dotted keys of a config class with their default and docstring."""
    out: dict[str, tuple[Any, str]] = {}
    docs = field_docs(cls)
    default = cls()
    for f in fields(cls):
        value = getattr(default, f.name)
        if is_dataclass(value):
            out.update(flat_keys(type(value), f"{prefix}{f.name}."))
        else:
            out[f"{prefix}{f.name}"] = (value, docs.get(f.name, ""))
    return out


def _coerce(value: Any, hint: Any, key: str) -> Any:
    """Convert a YAML or command-line value to the field's declared type."""
    try:
        return parse_value(value, hint)
    except ValueError as e:
        raise ConfigError(f"{key}: {e}") from None


def _build(cls: type, data: dict[str, Any], prefix: str = "") -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: expected a mapping")
    hints = get_type_hints(cls)
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        valid = ", ".join(sorted(f"{prefix}{n}" for n in names))
        raise ConfigError(
            f"unknown config key {prefix}{unknown[0]}; valid keys here: {valid}"
        )
    kwargs: dict[str, Any] = {}
    for f in fields(cls):
        if f.name not in data:
            continue
        default = getattr(cls(), f.name)
        if is_dataclass(default):
            kwargs[f.name] = _build(type(default), data[f.name], f"{prefix}{f.name}.")
        else:
            kwargs[f.name] = _coerce(data[f.name], hints[f.name], prefix + f.name)
    return cls(**kwargs)


def to_dict(config: Any) -> dict[str, Any]:
    """Nested plain dict of a config (tuples as lists), for YAML and wandb."""
    out = dataclasses.asdict(config)

    def fix(d: Any) -> Any:
        if isinstance(d, dict):
            return {k: fix(v) for k, v in d.items()}
        if isinstance(d, tuple):
            return list(d)
        return d

    return fix(out)


def _parse_scalar(text: str) -> Any:
    """A command-line value parsed as YAML (numbers, booleans, null, lists)."""
    try:
        return yaml.safe_load(io.StringIO(text))
    except yaml.YAMLError:
        return text


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``section.key=value`` strings to a nested dict (validated later)."""
    valid = flat_keys()
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected key=value")
        key, text = item.split("=", 1)
        key = key.strip()
        if key not in valid:
            raise ConfigError(
                f"unknown config key {key}; valid keys: {', '.join(sorted(valid))}"
            )
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = _parse_scalar(text)
    return data


def load_config(path: str | Path | None = None, overrides: list[str] = ()) -> Config:
    """Defaults, then the YAML file (if any), then ``key=value`` overrides."""
    data: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: config file not found")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: not valid YAML: {e}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: top level must be a mapping")
    data = apply_overrides(data, list(overrides))
    try:
        return _build(Config, data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}" if path else str(e)) from None


def preset_path(name: str) -> Path:
    """Path of a preset in ``deploy/configs`` by name (``paper``) or file path."""
    p = Path(name)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    here = Path(__file__).resolve().parents[2] / "deploy" / "configs"
    return here / f"{name}.yaml"


def save_config(config: Config, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(to_dict(config), sort_keys=False))


def with_overrides(config: Config, **sections: dict[str, Any]) -> Config:
    """Copy of ``config`` with some fields of some sections replaced (for code)."""
    changes = {k: replace(getattr(config, k), **v) for k, v in sections.items()}
    return replace(config, **changes)


def help_text() -> str:
    """Every key with its default and docstring, for ``--help``."""
    lines = []
    for key, (default, doc) in flat_keys().items():
        lines.append(f"  {key} = {default!r}\n      {doc}")
    return "\n".join(lines)
