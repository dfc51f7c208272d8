"""Config files (TOML) with validation that names the file, key, value and range.

A schema is a dict ``key -> Field | dict`` (a nested table), ``[dict]`` (an
array of tables) or a :class:`Tagged` table (or ``[Tagged]``) whose keys depend on
the value of one key (``type``). Units sit in the key names (``speed_kmh``,
``duration_s``).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = [
    "MAX_DURATION_S",
    "ConfigError",
    "Field",
    "RunError",
    "Tagged",
    "duration_field",
    "load_toml",
    "validate",
]

# Longest simulated run a config may ask for [s] (an hour of driving); the memory a run
# needs is checked as well, before it starts (workbench.simulate.check_memory).
MAX_DURATION_S = 3600.0


class ConfigError(ValueError):
    """A config file is malformed; the message names the file and the key."""


class RunError(RuntimeError):
    """A run failed at run time (a diverged simulation); the message names the config,
    the experiment and what failed. The command line exits with code 1."""


@dataclass(frozen=True)
class Field:
    """One config value: its type(s), range, choices and default.

    ``lo``/``hi`` are inclusive unless ``lo_open``/``hi_open``; ``required``
    keys have no default.
    """

    types: tuple[type, ...]
    default: Any = None
    required: bool = False
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[Any, ...] | None = None
    item_types: tuple[type, ...] | None = None  # for lists
    doc: str = ""

    def describe(self) -> str:
        parts = []
        if self.choices is not None:
            parts.append("one of " + ", ".join(repr(c) for c in self.choices))
        if self.lo is not None or self.hi is not None:
            lo = "-inf" if self.lo is None else repr(self.lo)
            hi = "inf" if self.hi is None else repr(self.hi)
            left = "(" if self.lo_open or self.lo is None else "["
            right = ")" if self.hi_open or self.hi is None else "]"
            parts.append(f"a number in {left}{lo}, {hi}{right}")
        if not parts:
            parts.append(" or ".join(_type_name(t) for t in self.types))
        return "; ".join(parts)


def duration_field(default: float, doc: str = "run length") -> Field:
    """A simulated duration [s] in (0, :data:`MAX_DURATION_S`]."""
    return Field((float,), default=default, lo=0.0, lo_open=True, hi=MAX_DURATION_S, doc=doc)


@dataclass(frozen=True)
class Tagged:
    """A table whose allowed keys depend on its ``tag`` key (e.g. ``type``).

    ``common`` holds the keys of every variant (the tag among them); ``variants()``
    returns ``{tag value: schema of that variant's own keys}``, looked up when a
    config is validated, so that variants registered later are known.
    """

    tag: str
    common: dict
    variants: Any  # Callable[[], dict[str, dict]]
    default: str | None = None  # tag value when the table omits it

    def schema_for(self, value: Any, where: str) -> dict:
        variants = self.variants()
        if value not in variants:
            raise ConfigError(
                f"{where} = {value!r} is not allowed; allowed: "
                + ", ".join(repr(v) for v in sorted(variants))
            )
        return {**self.common, **variants[value]}


def _validate_tagged(data: Any, spec: Tagged, source: str, prefix: str) -> dict:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: key '{prefix.rstrip('.')}' must be a table")
    if spec.tag not in data and spec.default is None:
        f = spec.common[spec.tag]
        raise ConfigError(f"{source}: missing required key '{prefix}{spec.tag}' ({f.describe()})")
    tag = data.get(spec.tag, spec.default)
    where = f"{source}: key '{prefix}{spec.tag}'"
    if not isinstance(tag, str):
        raise ConfigError(f"{where} = {tag!r} has type {type(tag).__name__}; expected string")
    schema = spec.schema_for(tag, where)
    out = validate(data, schema, source, prefix, variant=f"{spec.tag} = {tag!r}")
    out[spec.tag] = tag
    return out


def _type_name(t: type) -> str:
    return {float: "number", int: "integer", str: "string", bool: "boolean", list: "list"}.get(
        t, t.__name__
    )


def _check_value(f: Field, value: Any, where: str) -> Any:
    types = f.types
    ok_type = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
    if float in types and isinstance(value, int) and not isinstance(value, bool):
        ok_type = True
        value = float(value) if int not in types else value
    if not ok_type:
        raise ConfigError(
            f"{where} = {value!r} has type {type(value).__name__}; expected "
            f"{' or '.join(_type_name(t) for t in types)}"
        )
    if f.choices is not None:
        probe = (
            value.upper()
            if isinstance(value, str) and all(isinstance(c, str) and c.isupper() for c in f.choices)
            else value
        )
        if probe not in f.choices:
            raise ConfigError(f"{where} = {value!r} is not allowed; allowed: {f.describe()}")
        value = probe
    if isinstance(value, int | float) and not isinstance(value, bool):
        bad = not math.isfinite(value)
        if f.lo is not None:
            bad |= value <= f.lo if f.lo_open else value < f.lo
        if f.hi is not None:
            bad |= value >= f.hi if f.hi_open else value > f.hi
        if bad:
            raise ConfigError(f"{where} = {value!r} is out of range; allowed: {f.describe()}")
    if isinstance(value, list) and f.item_types is not None:
        for i, item in enumerate(value):
            if not isinstance(item, f.item_types) or isinstance(item, bool):
                raise ConfigError(
                    f"{where}[{i}] = {item!r} has type {type(item).__name__}; expected "
                    f"{' or '.join(_type_name(t) for t in f.item_types)}"
                )
    return value


def validate(data: dict, schema: dict, source: str, prefix: str = "", variant: str = "") -> dict:
    """Check ``data`` against ``schema``; return a copy with defaults filled in.

    ``schema`` may also be a :class:`Tagged` table. Raises :class:`ConfigError` naming
    ``source`` and the dotted key.
    """
    if isinstance(schema, Tagged):
        return _validate_tagged(data, schema, source, prefix)
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: key '{prefix.rstrip('.')}' must be a table")
    out: dict[str, Any] = {}
    for k in data:
        if k not in schema:
            allowed = ", ".join(sorted(schema))
            here = f" (for {variant})" if variant else ""
            raise ConfigError(
                f"{source}: unknown key '{prefix}{k}'; allowed keys here{here}: {allowed}"
            )
    for k, spec in schema.items():
        where = f"{source}: key '{prefix}{k}'"
        if isinstance(spec, Tagged):
            out[k] = _validate_tagged(data.get(k, {}), spec, source, f"{prefix}{k}.")
        elif isinstance(spec, dict):
            out[k] = validate(data.get(k, {}), spec, source, f"{prefix}{k}.")
        elif isinstance(spec, list):
            items = data.get(k, [])
            if not isinstance(items, list):
                raise ConfigError(f"{where} must be an array of tables ([[{prefix}{k}]])")
            item_spec = spec[0]
            check = _validate_tagged if isinstance(item_spec, Tagged) else validate
            out[k] = [
                check(item, item_spec, source, f"{prefix}{k}[{i}].") for i, item in enumerate(items)
            ]
        elif k in data:
            out[k] = _check_value(spec, data[k], where)
        elif spec.required:
            raise ConfigError(f"{source}: missing required key '{prefix}{k}' ({spec.describe()})")
        else:
            out[k] = spec.default
    return out


def load_toml(path: str | Path) -> dict:
    """Parse a TOML file, turning syntax errors into :class:`ConfigError`."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: config file not found") from exc
    except IsADirectoryError as exc:
        raise ConfigError(f"{path}: is a folder; a config is a TOML file") from exc
    except PermissionError as exc:
        raise ConfigError(f"{path}: config file not readable (permission denied)") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start}); "
            "a config is a UTF-8 TOML file"
        ) from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    except OSError as exc:
        raise ConfigError(f"{path}: config file cannot be read: {exc.strerror or exc}") from exc
