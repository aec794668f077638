"""Typed configs: dataclasses filled from YAML recipes and ``key.sub=value`` CLI overrides.

A recipe YAML only overrides defaults; an unknown key (a typo) or a value of the wrong type is an
error naming the key and the file, raised before anything runs. The resolved config is saved
with every run and checkpoint (:func:`to_dict`, :func:`save_yaml`).

Example:
    >>> from dataclasses import dataclass, field
    >>> @dataclass
    ... class Opt:
    ...     lr: float = 1e-3
    >>> @dataclass
    ... class Cfg:
    ...     steps: int = 10
    ...     opt: Opt = field(default_factory=Opt)
    >>> cfg = from_dict(Cfg, {"steps": 20}, overrides=["opt.lr=5e-4"])
    >>> cfg.steps, cfg.opt.lr
    (20, 0.0005)
"""

from __future__ import annotations

import dataclasses
import importlib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

__all__ = [
    "ConfigError",
    "from_dict",
    "load",
    "to_dict",
    "save_yaml",
    "parse_override",
    "import_object",
]

T = TypeVar("T")


class ConfigError(ValueError):
    """A bad recipe or override; the message names the key and where it came from."""


def _coerce(value: Any, tp: Any, key: str, where: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is Any or tp is typing.Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: {key}: bad value {value!r}")
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: {key} must be a mapping, got {value!r}")
        return _build(tp, value, where, prefix=f"{key}.")
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: {key} must be a list, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: {key} must have {len(args)} items, got {len(value)}")
            items = [
                _coerce(v, a, f"{key}[{i}]", where)
                for i, (v, a) in enumerate(zip(value, args, strict=True))
            ]
        else:
            a = args[0] if args else Any
            items = [_coerce(v, a, f"{key}[{i}]", where) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: {key} must be a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: {key} must be true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where}: {key} must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: {key} must be a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {key} must be a string, got {value!r}")
        return value
    return value


def _build(cls: type[T], data: dict, where: str, prefix: str = "") -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in data if k not in fields]
    if unknown:
        close = ", ".join(sorted(fields))
        raise ConfigError(
            f"{where}: unknown key {prefix}{unknown[0]} (known keys of {cls.__name__}: {close})"
        )
    kwargs = {k: _coerce(v, hints[k], prefix + k, where) for k, v in data.items()}
    return cls(**kwargs)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"a.b=1e-3"`` -> (["a", "b"], 0.001); the value is parsed as YAML."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected key=value")
    key, raw = text.split("=", 1)
    if not key.strip():
        raise ConfigError(f"override {text!r}: empty key")
    return key.strip().split("."), yaml.safe_load(raw) if raw.strip() else ""


def _merge(base: dict, path: list[str], value: Any) -> None:
    d = base
    for p in path[:-1]:
        d = d.setdefault(p, {})
        if not isinstance(d, dict):
            raise ConfigError(f"override {'.'.join(path)}: {p} is not a section")
    d[path[-1]] = value


def from_dict(
    cls: type[T],
    data: dict | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    where: str = "config",
) -> T:
    """Build ``cls`` from defaults, ``data`` (a recipe) and ``overrides`` (``key.sub=value``)."""
    merged = _nested_copy(data or {})
    for o in overrides:
        _merge(merged, *parse_override(o))
    if overrides:
        where = f"{where} with overrides {' '.join(overrides)}"
    return _build(cls, merged, where)


def _nested_copy(d: dict) -> dict:
    return {k: _nested_copy(v) if isinstance(v, dict) else v for k, v in d.items()}


def load(
    cls: type[T], path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()
) -> T:
    """Read a recipe YAML (optional) into ``cls`` with ``overrides`` applied."""
    data: dict = {}
    where = "defaults"
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{p}: no such recipe file")
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"{p}: not valid YAML ({e})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{p}: a recipe must be a mapping of keys to values")
        where = str(p)
    return from_dict(cls, data, overrides, where)


def to_dict(cfg: Any) -> Any:
    """A plain (YAML/JSON-able) dict of a dataclass config."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, list | tuple):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    return cfg


def save_yaml(cfg: Any, path: str | Path) -> Path:
    """Write the resolved config as YAML."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    return p


def import_object(spec: str, key: str) -> Any:
    """The object a ``"package.module:name"`` config value names.

    Raises:
        ConfigError: ``spec`` is malformed, the module does not import or lacks ``name``
            (the message names the config ``key``).
    """
    mod_name, sep, attr = spec.partition(":")
    if not sep or not mod_name or not attr:
        raise ConfigError(f"{key} = {spec!r}: expected 'package.module:name'")
    try:
        module = importlib.import_module(mod_name)
    except ImportError as e:
        raise ConfigError(f"{key} = {spec!r}: cannot import {mod_name} ({e})") from None
    try:
        return getattr(module, attr)
    except AttributeError:
        raise ConfigError(f"{key} = {spec!r}: {mod_name} has no {attr}") from None
