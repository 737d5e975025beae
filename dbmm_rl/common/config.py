"""Config checks shared by every app: where the packaged configs are, the strict schema walker.

Each app's config has a dataclass schema registered in Hydra's ``ConfigStore``; its fields are
made with :func:`schema_field` (choices, ranges, a list's length) or :func:`bool_field`.
:func:`check_schema` walks a composed config (a plain mapping) against the schema: unknown keys,
missing keys, wrong types (no string is taken for a number, no ``3`` for true), values outside the
choices or the range. It raises :class:`ConfigError` naming the key, its value and what is allowed;
an app adds its few cross-field rules after it.

>>> @dataclasses.dataclass
... class Demo:
...     n: int = schema_field(1, low=1)
...     mode: str = schema_field("fast", choices=("fast", "exact"))
>>> check_schema(Demo, {"n": 3, "mode": "exact"})
>>> check_schema(Demo, {"n": 0})
Traceback (most recent call last):
    ...
dbmm_rl.common.config.ConfigError: config key 'n' = 0 must be >= 1
>>> check_schema(Demo, {"mode": "slow"})
Traceback (most recent call last):
    ...
dbmm_rl.common.config.ConfigError: config key 'mode' = 'slow' is not allowed; allowed: fast, exact
"""
from __future__ import annotations

import dataclasses
import importlib.resources
import math
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from dataclasses import field
from typing import Any

from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import InterpolationResolutionError

from dbmm_rl.common.errors import UserError

__all__ = ["CONF_PATH", "CONF_DIR", "ConfigError", "schema_field", "bool_field", "check_schema", "validate_schema"]

# Where every Hydra app of the package finds its primary config (conf/ ships as dbmm_rl.conf):
# ``@hydra.main(config_path=CONF_PATH, config_name=..., version_base=None)``; CONF_DIR is the
# same directory on disk (for ``initialize_config_dir``), in a checkout or an installed wheel.
CONF_PATH = "pkg://dbmm_rl.conf"
CONF_DIR = str(importlib.resources.files("dbmm_rl.conf"))


class ConfigError(UserError):
    """A config value that cannot run; the message names the key, the value and what is allowed.

    Every app prints the message alone (no traceback) and exits with status 2.

    >>> issubclass(ConfigError, ValueError)
    True
    """


def schema_field(default: Any = MISSING, *, choices: Callable[[], Iterable[str]] | Iterable[str] | None = None,
                 low: float | None = None, high: float | None = None, low_open: bool = False,
                 high_open: bool = False, length: int | None = None, kind: type | None = None) -> Any:
    """A schema field; ``MISSING`` (the default): the YAML file must set it. ``choices``: the allowed
    strings (or a function returning them, read when a config is checked); ``low``/``high``: the
    range (open with ``low_open``/``high_open``), of every entry for a list; ``length``: a list's
    length; ``kind``: the type checked by :func:`check_schema` when it differs from the annotation.

    >>> Demo = dataclasses.make_dataclass("Demo", [("x", float, schema_field(0.5, low=0.0))])
    >>> dataclasses.fields(Demo)[0].metadata["low"]
    0.0
    """
    meta = {"choices": choices, "low": low, "high": high, "low_open": low_open, "high_open": high_open,
            "length": length, "kind": kind}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


def bool_field(default: Any = MISSING) -> Any:
    """A true/false field. Typed ``Any`` for OmegaConf, which would turn ``3`` or ``"yes"`` into
    true; :func:`check_schema` accepts only a real bool."""
    return schema_field(default, kind=bool)


_WORDS = {2: "two", 3: "three"}


def _allowed(choices: Any) -> tuple[str, ...]:
    return tuple(choices() if callable(choices) else choices)


def _check_value(hint: Any, value: Any, key: str, meta: Mapping[str, Any]) -> None:
    """One field: its type (strict: no string is taken for a number), choices and range."""
    hint = meta.get("kind") or hint
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    nullable = origin in (typing.Union, types.UnionType) and type(None) in args
    if nullable:
        hint = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if value is None:
            return
    if hint is Any:
        return
    if dataclasses.is_dataclass(hint):
        check_schema(hint, value, key)
        return
    or_null = " or null" if nullable else ""
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key {key!r} = {value!r} must be true or false{or_null}")
        return
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key {key!r} = {value!r} must be a string{or_null}")
        if meta.get("choices") is not None and value not in (allowed := _allowed(meta["choices"])):
            raise ConfigError(f"config key {key!r} = {value!r} is not allowed; allowed: {', '.join(allowed)}")
        return
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"config key {key!r} = {value!r} must be a mapping")
        return
    if origin is list:
        length, low, high = meta.get("length"), meta.get("low"), meta.get("high")
        ok = isinstance(value, (list, tuple)) and (length is None or len(value) == length)
        integers = args == (int,)
        ok = ok and all(_in_range(v, meta) and (not integers or isinstance(v, int)) for v in value)
        if not ok:
            count = _WORDS.get(length, str(length)) if length else "a list of"
            kind = "ints" if integers else "numbers"
            if low is not None and high is not None:
                bounds = f" in [{low:g}, {high:g}{')' if meta.get('high_open') else ']'}"
            else:
                bounds = f" >= {low:g}" if low is not None else ""
            raise ConfigError(f"config key {key!r} = {value!r} must be {count} {kind}{bounds}")
        return
    integer = hint is int
    ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type or (not integer and not math.isfinite(value)):
        raise ConfigError(f"config key {key!r} = {value!r} must be {'an int' if integer else 'a number'}{or_null}")
    low, high = meta.get("low"), meta.get("high")
    if low is not None and (value <= low if meta.get("low_open") else value < low):
        raise ConfigError(f"config key {key!r} = {value!r} must be {'>' if meta.get('low_open') else '>='} {low}")
    if high is not None and (value >= high if meta.get("high_open") else value > high):
        raise ConfigError(f"config key {key!r} = {value!r} must be {'<' if meta.get('high_open') else '<='} {high}")


def _in_range(value: Any, meta: Mapping[str, Any]) -> bool:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return False
    low, high = meta.get("low"), meta.get("high")
    if low is not None and (value <= low if meta.get("low_open") else value < low):
        return False
    return high is None or (value < high if meta.get("high_open") else value <= high)


def check_schema(schema: type, node: Any, path: str = "") -> None:
    """``node`` (a plain mapping) against the dataclass ``schema``: keys, types, choices, ranges.

    ``path``: the dotted key of ``node`` in the whole config (used in the messages). A key the
    schema does not have, or a key without a default that ``node`` lacks, is refused too.
    """
    if not isinstance(node, Mapping):
        raise ConfigError(f"config key {path!r} = {node!r} must be a mapping")
    hints = typing.get_type_hints(schema)
    fields = dataclasses.fields(schema)
    names = [f.name for f in fields]
    for key in node:
        if key not in names:
            where = f"{path}.{key}" if path else key
            raise ConfigError(f"config key {where!r} is not a key of {path or 'the config'!r}; "
                              f"allowed: {', '.join(names)}")
    for f in fields:
        key = f"{path}.{f.name}" if path else f.name
        if f.name not in node:
            has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
            if has_default and f.default != MISSING and not dataclasses.is_dataclass(hints[f.name]):
                continue
            raise ConfigError(f"config key {key!r} is missing")
        if isinstance(node[f.name], str) and node[f.name] == MISSING:
            raise ConfigError(f"config key {key!r} is missing: set it, e.g. {key}=...")
        _check_value(hints[f.name], node[f.name], key, f.metadata)


def validate_schema(schema: type, cfg: DictConfig | Mapping) -> dict:
    """:func:`check_schema` on a composed config (resolved to plain containers first); returns
    the plain mapping, for the app's cross-field checks.

    >>> @dataclasses.dataclass
    ... class Demo:
    ...     fraction: float = schema_field(0.2, low=0.0, high=1.0, low_open=True, high_open=True)
    >>> validate_schema(Demo, OmegaConf.create({"fraction": 0.5}))
    {'fraction': 0.5}
    >>> validate_schema(Demo, {"fraction": "half"})
    Traceback (most recent call last):
        ...
    dbmm_rl.common.config.ConfigError: config key 'fraction' = 'half' must be a number
    """
    if isinstance(cfg, DictConfig):
        cfg = _plain(schema, cfg)
    check_schema(schema, cfg)
    return dict(cfg)


def _plain(schema: type, cfg: DictConfig) -> dict:
    """``cfg`` as plain containers, resolved; a section the schema leaves untyped (``Any``, e.g. the
    trainer's ``loop`` group that a benchmark's config file sets beside ``env``) stays unresolved
    when it refers to keys this app does not have."""
    loose = {f.name for f in dataclasses.fields(schema) if f.type in (Any, "Any")} if dataclasses.is_dataclass(
        schema) else set()
    try:
        return OmegaConf.to_container(cfg, resolve=True)
    except InterpolationResolutionError:
        pass
    out = OmegaConf.to_container(cfg, resolve=False)
    for key in cfg:
        if key in loose:
            continue
        node = cfg._get_node(key)
        if OmegaConf.is_config(node):
            out[key] = OmegaConf.to_container(node, resolve=True)
        elif OmegaConf.is_interpolation(cfg, key):
            out[key] = cfg[key]  # the error, if any, names this key
    return out
