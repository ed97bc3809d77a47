"""Typed dataclass configs on the command line: one override path for every trainer.

Each config is a dataclass with a comment on every field, and each component keeps its named presets as
instances of it (``SFT_PRESETS``, ``RL_PRESETS``, ``STUDY_PRESETS``). Two ways in, both typed from the dataclass:

* :func:`config_options` turns a config's fields into a typer command's options (``--field-name``, help from
  the field's comment, ``None`` when not given), so a command states only what is not a config field;
* :func:`parse_overrides` reads ``KEY=VALUE`` items (``--tiny d_model=96``, ``--hf lora_rank=8``).

Either way the result is a dict of the fields given, applied on top of a preset with :func:`apply`.
"""

from __future__ import annotations

import functools
import inspect
import re
import typing
from dataclasses import MISSING, fields, is_dataclass, replace
from typing import Any, Callable, Optional

from robosteer.errors import RobosteerError

_SCALARS = (bool, int, float, str)


def field_docs(cls: type) -> dict[str, str]:
    """Each field's comment in the class source (the ``# ...`` after it and the comment lines that follow)."""
    try:
        src = inspect.getsource(cls).splitlines()
    except (OSError, TypeError):
        return {}
    names = {f.name for f in fields(cls)}
    docs: dict[str, str] = {}
    current = None
    for line in src:
        m = re.match(r"\s{4}(\w+)\s*:[^#]*?(?:#\s*(.*))?$", line)
        if m and m.group(1) in names:
            current = m.group(1)
            docs[current] = (m.group(2) or "").strip()
            continue
        c = re.match(r"\s{4}#\s*(.*)$", line)
        if c and current is not None:
            docs[current] = (docs[current] + " " + c.group(1).strip()).strip()
        else:
            current = None
    return docs


def field_types(cls: type) -> dict[str, Any]:
    """Resolved field types: ``int``, ``float``, ``bool``, ``str``, ``list`` (of str), ``dict``, a nested
    dataclass, or ``(T, None)`` for an optional scalar."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in fields(cls):
        t = hints[f.name]
        args = typing.get_args(t)
        if type(None) in args:
            inner = [a for a in args if a is not type(None)]
            out[f.name] = (inner[0], None) if len(inner) == 1 else t
        else:
            out[f.name] = typing.get_origin(t) or t
    return out


def _default(f: Any) -> Any:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return None


def parse_value(kind: Any, text: str, what: str) -> Any:
    """``text`` as a value of field type ``kind``; one clear error naming ``what`` otherwise."""
    optional = isinstance(kind, tuple)
    if optional:
        if text.lower() in ("none", "null", ""):
            return None
        kind = kind[0]
    try:
        if kind is bool:
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return text.lower() in ("true", "1")
        if kind is list:
            return [v for v in text.split(",") if v]
        if kind in (int, float, str):
            return kind(text)
    except ValueError:
        raise RobosteerError(f"{what}={text!r}: expected a {kind.__name__}") from None
    raise RobosteerError(f"{what}: a {kind} setting cannot be given as KEY=VALUE")


def parse_overrides(cls: type, items: list[str] | None, flag: str, exclude: tuple[str, ...] = ()) -> dict[str, Any]:
    """``["d_model=96", "temporal_attention=true"]`` -> typed overrides of ``cls``'s fields (``--tiny``,
    ``--hf``); an unknown key answers "did you mean"."""
    from robosteer.registry import did_you_mean

    types = {k: v for k, v in field_types(cls).items() if k not in exclude}
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, val = item.partition("=")
        if not sep:
            raise RobosteerError(f"{flag} {item!r}: expected KEY=VALUE")
        if key not in types:
            raise RobosteerError(f"unknown {cls.__name__} field {key!r}{did_you_mean(key, list(types))}")
        out[key] = parse_value(types[key], val, f"{flag} {key}")
    return out


def apply(cfg: Any, overrides: dict[str, Any]) -> Any:
    """A copy of the dataclass ``cfg`` with ``overrides`` (nested dataclass fields take dicts)."""
    out = {}
    for k, v in overrides.items():
        cur = getattr(cfg, k)
        out[k] = replace(cur, **v) if is_dataclass(cur) and isinstance(v, dict) else v
    return replace(cfg, **out)


def config_options(cls: type, skip: tuple[str, ...] = (), flags: dict[str, tuple[str, ...]] | None = None,
                   into: str = "overrides") -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorate a typer command so every scalar field of ``cls`` (but those in ``skip`` and the command's own
    parameters) is an option, ``--field-name`` unless ``flags`` names others; the fields given on the command
    line reach the command as the dict parameter ``into``."""
    flags = flags or {}
    docs, types = field_docs(cls), field_types(cls)
    defaults = {f.name: _default(f) for f in fields(cls)}

    def deco(fn: Callable[..., Any]) -> Callable[..., Any]:
        import typer

        sig = inspect.signature(fn)
        own = [p for p in sig.parameters.values() if p.name != into]
        taken = {p.name for p in own}
        extra = []
        for name, kind in types.items():
            base = kind[0] if isinstance(kind, tuple) else kind
            if name in skip or name in taken or base not in _SCALARS:
                continue
            decls = flags.get(name, (f"--{name.replace('_', '-')}",))
            if base is bool:
                decls = tuple(f"{d}/--no-{d[2:]}" for d in decls[:1])
            help_ = docs.get(name, "")
            shown = defaults[name]
            help_ = f"{help_} (default preset: {shown})" if help_ else f"(default preset: {shown})"
            extra.append(inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=Optional[base],
                                           default=typer.Option(None, *decls, help=help_, show_default=False)))
        names = {p.name for p in extra}

        @functools.wraps(fn)
        def wrapper(**kwargs: Any) -> Any:
            given = {k: kwargs.pop(k) for k in list(kwargs) if k in names}
            return fn(**kwargs, **{into: {k: v for k, v in given.items() if v is not None}})

        wrapper.__signature__ = sig.replace(parameters=[p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own]
                                            + extra)
        return wrapper

    return deco


__all__ = ["apply", "config_options", "field_docs", "field_types", "parse_overrides", "parse_value"]
