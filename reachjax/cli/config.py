"""``--config FILE``: a ``.toml`` or ``.json`` table of settings, checked against a settings
dataclass's fields (no JAX)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path


def read_settings_file(path) -> dict:
    """The table of a ``.toml`` or ``.json`` settings file (no JAX)."""
    path = Path(path)
    if path.suffix.lower() not in (".toml", ".json"):
        raise ValueError(f"--config {path}: a settings file ends in .toml or .json")
    if not path.is_file():
        raise FileNotFoundError(f"--config {path} does not exist or is not a file")
    text = path.read_bytes().decode("utf-8", errors="replace")
    if path.suffix.lower() == ".toml":
        import tomllib

        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"--config {path} is not valid TOML ({err})".replace("\n", " ")) from None
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"--config {path} is not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"--config {path} must hold a table of settings; got {type(data).__name__}")
    return data


def settings_from_file(cls, data: dict, path) -> dict:
    """``data`` checked against the fields of the dataclass ``cls``: unknown keys refused by name,
    each value of its field's type (an int where a float is expected is fine)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise ValueError(f"--config {path}: unknown setting{'s' if len(unknown) > 1 else ''} "
                         f"{', '.join(map(repr, unknown))}; {cls.__name__} fields: {', '.join(fields)}")
    out = {}
    for key, value in data.items():
        default = fields[key].default
        if isinstance(default, bool):
            ok, kind = isinstance(value, bool), "true or false"
        elif isinstance(default, int):
            ok, kind = isinstance(value, int) and not isinstance(value, bool), "an integer"
        elif isinstance(default, float):
            ok, kind = isinstance(value, (int, float)) and not isinstance(value, bool), "a number"
            value = float(value) if ok else value
        else:
            ok, kind = isinstance(value, type(default)), f"a {type(default).__name__}"
        if not ok:
            raise ValueError(f"--config {path}: {key} must be {kind}; got {value!r}")
        out[key] = value
    return out
