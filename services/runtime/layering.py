"""How settings are declared (`setting`) and layered, for any settings dataclass:

    dataclass default  →  TOML file section  →  CURVVAE_* environment  →  CLI flags

Nested dataclasses become TOML sub-tables, `_`-joined env names and `-`-joined flags: for a
field path `zenoh.mode` of the section `planner`, TOML `[planner.zenoh] mode`, env
`CURVVAE_ZENOH_MODE` (one unit = one service), flag `--zenoh-mode`. Every bad value raises one
`ConfigError` naming the setting, the value and where it came from.

Types and bounds are msgspec's: each value is `msgspec.convert`ed to its field's type, with the
setting's min/max as `msgspec.Meta(ge=, le=)`; strictly from TOML (a quoted number stays a
string), with `strict=False` from the text of env and flags ("1e3", "true"). msgspec is already
the wire contract's library, so this costs no dependency; pydantic-settings would add pydantic
and its compiled core, and its CLI source writes other flags and help than the ones users have.
Read here is only what text cannot say by itself (comma lists, yes/no/on/off, "" for none), and
the error's wording, which comes from the declaration rather than from msgspec's message.

`services.runtime.config` re-exports all of this beside the settings every service has.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import re
import tomllib
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import msgspec

__all__ = ["CONFIG_ENV", "ENV_PREFIX", "SERVICES", "ConfigError", "add_arguments", "load_settings", "setting",
           "settings_from_args", "settings_as_dict"]

ENV_PREFIX = "CURVVAE_"
#: Environment variable naming the TOML file (the `--config` flag wins over it).
CONFIG_ENV = "CURVVAE_CONFIG"
#: The services, each one section of a settings file (and one port of the embedded mesh).
SERVICES = ("router", "model_server", "planner", "rt_controller", "sim_robot", "console", "recorder")

T = TypeVar("T")


class ConfigError(ValueError):
    """A setting is invalid; the message names the setting, the value and its source."""


def setting(default: Any = dataclasses.MISSING, *, help: str, default_factory: Callable[[], Any] | Any =
            dataclasses.MISSING, min: float | None = None, max: float | None = None,
            check: Callable[[Any], str | None] | None = None, aliases: Sequence[str] = ()) -> Any:
    """Declare one setting: a dataclass field with help text and validation.

    `min`/`max` bound the value (inclusive); `check(value)` returns an error reason (or None) and
    runs on the final value whichever layer it came from. `aliases` are further flags for it
    (`--port-offset` for `--zenoh-embedded-port-offset`).
    """
    bounds = msgspec.Meta(ge=min, le=max) if min is not None or max is not None else None
    meta = {"help": help, "bounds": bounds, "check": check, "aliases": tuple(aliases)}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


_EXPECTED = {bool: "a boolean (true/false)", int: "an integer", float: "a number", str: "a string", Path: "a path"}
_WORDS = {"yes": "true", "on": "true", "no": "false", "off": "false"}  # msgspec reads true/false/1/0


def _optional(tp: Any) -> tuple[Any, bool]:
    args = typing.get_args(tp) if typing.get_origin(tp) in (typing.Union, types.UnionType) else ()
    return (args[0], True) if len(args) == 2 and args[1] is type(None) else (tp, False)


@dataclasses.dataclass(frozen=True)
class _Leaf:
    path: tuple[str, ...]  # ("zenoh", "mode")
    field: dataclasses.Field
    tp: Any  # the declared type; `typed` adds the setting's bounds

    name = property(lambda self: ".".join(self.path))
    flag = property(lambda self: "--" + "-".join(self.path).replace("_", "-"))
    dest = property(lambda self: "setting:" + self.name)
    base = property(lambda self: _optional(self.tp)[0])

    @property
    def typed(self) -> Any:
        bounds, (base, optional) = self.field.metadata.get("bounds"), _optional(self.tp)
        return self.tp if bounds is None else Annotated[base, bounds] | None if optional else Annotated[base, bounds]


def _leaves(cls: type, prefix: tuple[str, ...] = ()) -> list[_Leaf]:
    hints = typing.get_type_hints(cls)
    return [leaf for f in dataclasses.fields(cls) for leaf in (
        _leaves(hints[f.name], prefix + (f.name,)) if dataclasses.is_dataclass(hints[f.name])
        else [_Leaf(prefix + (f.name,), f, hints[f.name])])]


def _path(tp: type, value: Any) -> Any:  # msgspec's dec_hook for the one type it lacks
    if tp is Path and isinstance(value, (str, Path)) and str(value):
        return Path(value).expanduser()
    raise TypeError("not a path")


def _from_text(leaf: _Leaf, value: str) -> Any:
    """An env or flag string as msgspec's input: comma lists split, yes/no/on/off, "" for none."""
    if value == "" and leaf.base is not leaf.tp:
        return None
    if typing.get_origin(leaf.base) is tuple:
        return [v.strip() for v in value.split(",") if v.strip()]
    return _WORDS.get(value.lower(), value) if leaf.base is bool else value


def _reason(leaf: _Leaf, value: Any, strict: bool) -> str:
    """Why msgspec refused `value`, in the words of the setting's declaration."""
    try:
        v = msgspec.convert(value, leaf.tp, strict=strict, dec_hook=_path)
    except msgspec.ValidationError:
        tp = leaf.base
        if typing.get_origin(tp) is Literal:
            return "must be one of " + ", ".join(map(str, typing.get_args(tp)))
        if typing.get_origin(tp) is tuple:
            if not isinstance(value, (list, tuple)):
                return "must be a list"
            tp = typing.get_args(tp)[0]
        return "must be " + _EXPECTED.get(tp, repr(tp))
    bounds = leaf.field.metadata["bounds"]
    return f"must be >= {bounds.ge}" if bounds.ge is not None and not v >= bounds.ge else f"must be <= {bounds.le}"


def _value(leaf: _Leaf, raw: Any, source: str, text: bool) -> Any:
    """One setting's final value: converted, bounded and checked, or a ConfigError naming it."""
    value = _from_text(leaf, raw) if text and isinstance(raw, str) else raw
    if typing.get_origin(leaf.base) is Literal and isinstance(value, str):
        value = value.lower()
    try:
        out = msgspec.convert(value, leaf.typed, strict=not text, dec_hook=_path)
        reason = leaf.field.metadata["check"](out) if leaf.field.metadata.get("check") else None
    except msgspec.ValidationError:
        reason = _reason(leaf, value, not text)
    if reason:
        raise ConfigError(f"invalid setting {leaf.name} = {raw!r} (from {source}): {reason}")
    return out


def add_arguments(parser: argparse.ArgumentParser, cls: type, only: Sequence[str] | None = None,
                  title: str = "settings (also TOML file and CURVVAE_* environment)") -> None:
    """Add one flag per setting of `cls` (nested fields as `--zenoh-mode`), plus `--config`.

    `only` (dotted names such as "zenoh.connect") restricts the flags to those settings and leaves out
    `--config`: a client command takes a few of the services' own settings, with the same flags and help.
    Flags default to "not given", so only flags actually passed override the lower layers; their values
    are converted by `settings_from_args`, not argparse, so errors read the same whatever the source.
    """
    group = parser.add_argument_group(title)
    if only is None and not any(a.dest == "config" for a in parser._actions):
        group.add_argument("--config", metavar="PATH", default=None,
                           help=f"TOML settings file (default: ${CONFIG_ENV})")
    leaves = _leaves(cls)
    if only is not None:
        if unknown := set(only) - {leaf.name for leaf in leaves}:
            raise TypeError(f"{cls.__name__} has no settings {sorted(unknown)}")
        leaves = [leaf for leaf in leaves if leaf.name in only]
    for leaf in leaves:
        flags, help_text = (*leaf.field.metadata.get("aliases", ()), leaf.flag), leaf.field.metadata.get("help", "")
        kw: dict[str, Any] = {"dest": leaf.dest, "default": argparse.SUPPRESS, "help": help_text}
        if leaf.base is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(leaf.base) is tuple:
            kw.update(action="append", metavar="VALUE", help=help_text + " (repeatable or comma-separated)")
        else:
            choices = typing.get_args(leaf.base) if typing.get_origin(leaf.base) is Literal else None
            kw["metavar"] = "{" + ",".join(choices) + "}" if choices else leaf.path[-1].upper()
        group.add_argument(*flags, **kw)


_TABLE_HEADER = re.compile(r"^\s*\[+\s*([A-Za-z0-9_.\"' -]+?)\s*\]")


def _line_of(path: Path, section: str) -> str:
    """' line N' of `[section]` (or `[section.x]`) in a TOML file, for error messages."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    for n, line in enumerate(lines, 1):
        m = _TABLE_HEADER.match(line)
        if m and m.group(1).replace('"', "").replace("'", "").split(".")[0].strip() == section:
            return f" line {n}"
    return ""


def _toml_table(path: Path, section: str) -> dict[str, Any]:
    """The `[section]` table of a settings file, after checking the file whole: every top-level table
    must be one of the services' sections (a misspelt `[planer]` would otherwise be ignored silently and
    the service would run on its defaults), and nothing may stand outside a section."""
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {str(path)!r}") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read config file {str(path)!r}: {exc}") from None
    known = sorted({*SERVICES, section})
    for name, value in doc.items() if section else ():
        if not isinstance(value, dict):
            raise ConfigError(f"{str(path)!r}: setting {name!r} stands outside any section; put it under [{section}]")
        if name not in known:
            raise ConfigError(f"{str(path)!r}{_line_of(path, name)}: unknown section [{name}] "
                              f"(known: {', '.join(f'[{k}]' for k in known)})")
    table: Any = doc
    for part in section.split(".") if section else ():
        table = table.get(part, {}) if isinstance(table, dict) else {}
    if not isinstance(table, dict):
        raise ConfigError(f"{str(path)!r}: [{section}] is not a table")
    return table


def _flatten(table: dict[str, Any], cls: type, where: str, prefix: tuple[str, ...] = ()) -> dict[tuple, Any]:
    """{path: (value, source, is_text)} of a TOML table; unknown keys are errors that list the known ones."""
    hints, names = typing.get_type_hints(cls), {f.name for f in dataclasses.fields(cls)}
    sect, out = where + "".join(f".{p}" for p in prefix) + "]", {}
    for key, value in table.items():
        path, dotted = prefix + (key,), ".".join(prefix + (key,))
        if key not in names:
            raise ConfigError(f"unknown setting {dotted!r} in {sect} (known: {', '.join(sorted(names))})")
        if not dataclasses.is_dataclass(hints[key]):
            out[path] = (value, sect, False)
        elif isinstance(value, dict):
            out.update(_flatten(value, hints[key], where, path))
        else:
            raise ConfigError(f"setting {dotted!r} in {sect} must be a table")
    return out


def load_settings(cls: type[T], argv: Sequence[str] | None = None, *, env: Mapping[str, str] | None = None,
                  toml_path: str | Path | None = None, section: str | None = None, env_prefix: str = ENV_PREFIX,
                  parser: argparse.ArgumentParser | None = None) -> T:
    """Build `cls` from defaults → TOML `[section]` → environment → CLI flags.

    `argv` defaults to `sys.argv[1:]`, `env` to `os.environ`. The TOML file is the `--config` flag, else
    `$CURVVAE_CONFIG`, else `toml_path`, else none. `section` defaults to the default `name` of `cls`
    (the service name). Raises ConfigError.
    """
    if parser is None:
        parser = argparse.ArgumentParser(description=(cls.__doc__ or "").strip().splitlines()[0])
    add_arguments(parser, cls)
    ns = parser.parse_args(argv)
    return settings_from_args(cls, ns, env=env, toml_path=toml_path, section=section, env_prefix=env_prefix)


def settings_from_args(cls: type[T], ns: argparse.Namespace, *, env: Mapping[str, str] | None = None,
                       toml_path: str | Path | None = None, section: str | None = None,
                       env_prefix: str = ENV_PREFIX, only: Sequence[str] | None = None) -> T:
    """The layering of `load_settings` for flags already parsed (`add_arguments` added them).

    `only`: the settings the flags were added for; only those are read from the environment too, and no
    TOML file is read.
    """
    env, base = os.environ if env is None else env, cls()
    section = getattr(base, "name", "") if section is None else section
    leaves = [leaf for leaf in _leaves(cls) if only is None or leaf.name in only]
    raw: dict[tuple, tuple[Any, str, bool]] = {}  # path -> (value, source, is_text), later layers win
    if path := None if only is not None else getattr(ns, "config", None) or env.get(CONFIG_ENV) or toml_path:
        raw.update(_flatten(_toml_table(Path(path), section), cls, f"file {str(path)!r} [{section}"))
    for leaf in leaves:
        if (name := env_prefix + "_".join(leaf.path).upper()) in env:
            raw[leaf.path] = (env[name], f"env {name}", True)
        if hasattr(ns, leaf.dest):
            v = getattr(ns, leaf.dest)
            v = ",".join(v) if isinstance(v, list) else v  # repeated flag: comma lists and repeats mix
            raw[leaf.path] = (v, f"flag {leaf.flag}", not isinstance(v, bool))
    tree: dict[str, Any] = {}
    for leaf in leaves:
        node = tree
        for p in leaf.path[:-1]:
            node = node.setdefault(p, {})
        node[leaf.path[-1]] = _value(leaf, *raw.get(leaf.path, (functools.reduce(getattr, leaf.path, base), "default", False)))
    try:
        return _build(cls, base, tree)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"invalid settings: {exc}") from None


def _build(cls: type, base: Any, tree: dict[str, Any]) -> Any:
    hints = typing.get_type_hints(cls)
    return dataclasses.replace(base, **{k: _build(hints[k], getattr(base, k), v) if isinstance(v, dict) else v
                                        for k, v in tree.items()})


def settings_as_dict(settings: Any) -> dict[str, Any]:
    """Flat `{"zenoh.mode": "peer", ...}` view, for start-up logs and artifacts."""
    out: dict[str, Any] = {}
    for leaf in _leaves(type(settings)):
        v = functools.reduce(getattr, leaf.path, settings)
        out[leaf.name] = str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v
    return out
