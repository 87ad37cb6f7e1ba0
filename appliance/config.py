"""Read a TOML configuration file into :class:`appliance.settings.Settings`.

The dataclasses in :mod:`appliance.settings` are the only description of what
can be configured; this module walks their fields to check a file, so a new
setting needs no code here. Every problem stops start-up with one line that
names the file, the line and the dotted key, and all problems of a file are
reported together, so an operator at the vehicle fixes them in one pass
instead of one restart per typo. ``palletd check-config`` prints exactly the
lines start-up would.

tomllib gives no line numbers for keys, hence :func:`key_lines`, a small
scanner that maps each dotted key to the line that sets it.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import re
import tomllib
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from appliance import pallet_types
from appliance.estimator import slicing
from appliance.pallet_types import PalletType
from appliance.settings import RS_FILTERS, CustomPalletSettings, PalletSettings, Settings, SourceSettings

Key = tuple[str, ...]

__all__ = [
    "ConfigError",
    "Problem",
    "configured_type_names",
    "default_settings",
    "dump_toml",
    "key_lines",
    "load_config",
    "pallet_type_names",
    "parse_config",
    "parse_listen",
    "resolve_pallet_type",
    "resolve_pallet_types",
    "settings_to_dict",
]


# --------------------------------------------------------------------------- errors


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a config file; ``str()`` is the line shown to the user."""

    filename: str
    line: int | None
    message: str

    def __str__(self) -> str:
        where = f"{self.filename}:{self.line}" if self.line else self.filename
        return f"{where}: {self.message}"


class ConfigError(Exception):
    """The config file cannot be used. ``str()`` is one line per problem, in file order."""

    def __init__(self, problems: Sequence[Problem]) -> None:
        self.problems = sorted(problems, key=lambda p: p.line or 0)
        super().__init__("\n".join(str(p) for p in self.problems))


# --------------------------------------------------------------------------- public API


def default_settings() -> Settings:
    """The settings an empty config file gives."""
    return Settings()


def load_config(path: str | Path, lines: dict[Key, int] | None = None) -> Settings:
    """Read and check a config file; raises :class:`ConfigError` naming the file.

    ``lines``, when given, is filled with the line of each dotted key the file sets (:func:`key_lines`): the
    diagnostics page says per effective value whether it is a default or which line of the file set it.
    """
    filename = str(path)
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ConfigError([Problem(filename, None, "config file not found")]) from None
    except UnicodeDecodeError as exc:
        raise ConfigError([Problem(filename, None, f"config file is not UTF-8 text: {exc}")]) from None
    except OSError as exc:
        raise ConfigError([Problem(filename, None, f"cannot read config file: {exc.strerror or exc}")]) from None
    return parse_config(text, filename, lines)


def parse_config(text: str, filename: str, lines: dict[Key, int] | None = None) -> Settings:
    """Parse and check TOML text; ``filename`` is only used in messages, ``lines`` as in :func:`load_config`."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([_syntax_problem(exc, text, filename)]) from None
    index = key_lines(text)
    if lines is not None:
        lines.update(index)
    checker = _Checker(filename, index)
    settings = checker.check(data)
    if checker.problems:
        raise ConfigError(checker.problems)
    return settings


def parse_listen(text: str) -> tuple[str, int] | None:
    """``[diagnostics] listen`` as (host, port); None for "" (the page is off). Raises ValueError saying why.

    A bare port means 127.0.0.1: the page shows the camera's picture and the whole config, so it is reachable
    from another machine only when a host is written out (``0.0.0.0:8080``), never by leaving the host away.
    """
    text = text.strip()
    if not text:
        return None
    if text.isdigit():
        host, port_text = "127.0.0.1", text
    elif text.startswith("["):                                  # [::1]:8080
        host, sep, port_text = text[1:].partition("]:")
        if not sep or not host:
            raise ValueError("expected HOST:PORT, [IPv6]:PORT or PORT")
    else:
        host, sep, port_text = text.rpartition(":")
        if not sep:
            raise ValueError("expected HOST:PORT, [IPv6]:PORT or PORT")
        if not host:
            raise ValueError("the host is missing: write 127.0.0.1:PORT (this machine only) or 0.0.0.0:PORT "
                             "(every interface)")
        if ":" in host:
            raise ValueError("an IPv6 address goes in brackets: [::1]:8080")
    if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ValueError(f"port {port_text!r}: must be a number from 1 to 65535")
    return host, int(port_text)


def pallet_type_names(pallet: PalletSettings) -> list[str]:
    """The pallet types a PLC names by index (the ``pallet_type`` command and register): the built-ins in their
    catalogue order, then the config's custom ones by name."""
    return [*pallet_types.BUILTIN, *sorted(pallet.custom)]


def configured_type_names(pallet: PalletSettings) -> list[str]:
    """The pallet types ``[pallet]`` configures, the default target type first: ``types``, or ``type`` alone."""
    return list(pallet.types) if pallet.types else [pallet.type]


def resolve_pallet_type(pallet: PalletSettings) -> PalletType:
    """The :class:`PalletType` that ``[pallet]`` selects (with ``types``: the first, the default target type):
    a built-in or a ``[pallet.custom.NAME]`` table.

    Custom tables are kept as :class:`CustomPalletSettings` in the settings (so
    they print back as TOML); this is where the rest of the program turns them
    into geometry.
    """
    return resolve_named_type(pallet, configured_type_names(pallet)[0])


def resolve_pallet_types(pallet: PalletSettings) -> list[PalletType]:
    """Every type ``[pallet]`` configures (``types``, or ``type`` alone), the default target type first."""
    return [resolve_named_type(pallet, name) for name in configured_type_names(pallet)]


def resolve_named_type(pallet: PalletSettings, name: str) -> PalletType:
    """One type by name: a ``[pallet.custom.NAME]`` table of ``pallet`` or a built-in (KeyError for neither)."""
    if name in pallet.custom:
        return pallet_types.custom(name, **dataclasses.asdict(pallet.custom[name]))
    return pallet_types.builtin(name)


def running_settings(settings: Settings) -> Settings:
    """The settings as the estimator runs with them: the slice depth deepened for the configured types where the
    file left it short (:func:`slicing.fitted_depth_mm`). ``check-config --print`` writes these, so that a
    printed config passes its own slice-overlap check when read back (where the depth is then written)."""
    depth = slicing.fitted_depth_mm(settings.estimator, *resolve_pallet_types(settings.pallet))
    if depth == settings.estimator.slice_depth_mm:
        return settings
    return dataclasses.replace(settings, estimator=dataclasses.replace(settings.estimator, slice_depth_mm=depth))


def settings_to_dict(settings: Settings) -> dict[str, Any]:
    """Settings as nested plain dicts, section by section, as a TOML file would hold them."""
    return dataclasses.asdict(settings)


def dump_toml(settings: Settings, docs: bool = True) -> str:
    """The effective settings as TOML that :func:`parse_config` reads back to the same settings.

    A tiny emitter for the simple types the settings hold (tomli-w is not a
    dependency). With ``docs`` each key carries its field's doc as a comment.
    """
    out: list[str] = []
    for section in dataclasses.fields(settings):
        obj = getattr(settings, section.name)
        out.append(f"[{_toml_key(section.name)}]")
        out.extend(_toml_lines(obj, docs))
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if isinstance(value, dict):             # a table of tables: [pallet.custom.NAME]
                for name, table in value.items():
                    out.append("")
                    out.append("[" + ".".join(_toml_key(k) for k in (section.name, f.name, name)) + "]")
                    out.extend(_toml_lines(table, docs))
        out.append("")
    return "\n".join(out)


def _toml_lines(obj: Any, docs: bool) -> list[str]:
    """``key = value`` for each field of a settings dataclass but its tables of tables, with the doc as a comment."""
    out = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, dict):
            continue
        line = f"{_toml_key(f.name)} = {_toml_value(value)}"
        doc = f.metadata.get("doc", "") if docs else ""
        out.append(f"{line}  # {doc}" if doc else line)
    return out


# --------------------------------------------------------------------------- key -> line index

_BARE_KEY = r"[A-Za-z0-9_-]+"
_BASIC_STR = r'"(?:[^"\\\n]|\\.)*"'
_LITERAL_STR = r"'[^'\n]*'"
_SIMPLE_KEY = rf"(?:{_BARE_KEY}|{_BASIC_STR}|{_LITERAL_STR})"
_DOTTED_KEY = rf"{_SIMPLE_KEY}(?:\s*\.\s*{_SIMPLE_KEY})*"
_KEY_VALUE_RE = re.compile(rf"\s*({_DOTTED_KEY})\s*=(.*)")
_HEADER_RE = re.compile(rf"\s*(\[\[?)\s*({_DOTTED_KEY})\s*\]\]?\s*(?:#.*)?$")
_STRINGS_RE = re.compile(rf"{_BASIC_STR}|{_LITERAL_STR}")


def key_lines(text: str) -> dict[Key, int]:
    """Map each dotted key set in ``text`` to its 1-based line.

    Table headers map to their line; ``a.b = 1`` maps ``prefix + (a, b)``.
    Keys inside inline tables and multi-line arrays are not indexed: a lookup
    falls back to the nearest indexed parent (see :meth:`_Checker.line_of`),
    which is the line of the ``key = {...}`` or ``key = [`` that holds them.
    Only meant for text tomllib has accepted, so it need not reject anything.
    """
    index: dict[Key, int] = {}
    prefix: Key = ()
    depth = 0                       # open brackets of a multi-line array / inline table
    closing: str | None = None      # delimiter of an open multi-line string
    for number, line in enumerate(text.splitlines(), start=1):
        if closing is not None:
            if closing in line:
                depth += _bracket_depth(line.split(closing, 1)[1])
                closing = None
            continue
        if depth > 0:
            depth += _bracket_depth(line)
            continue
        header = _HEADER_RE.match(line)
        if header:
            prefix = _decode_key(header.group(2))
            index.setdefault(prefix, number)
            continue
        pair = _KEY_VALUE_RE.match(line)
        if not pair:
            continue
        key = prefix + _decode_key(pair.group(1))
        for i in range(len(prefix) + 1, len(key) + 1):
            index.setdefault(key[:i], number)
        value = pair.group(2)
        for delim in ('"""', "'''"):
            if value.count(delim) % 2 == 1:
                closing = delim
                break
        else:
            depth = _bracket_depth(value)
    return index


def _decode_key(text: str) -> Key:
    """Dotted key text to its parts, letting tomllib undo quoting and escapes."""
    node: Any = tomllib.loads(f"{text} = 0")
    parts: list[str] = []
    while isinstance(node, dict):
        (name, node), = node.items()
        parts.append(name)
    return tuple(parts)


def _bracket_depth(text: str) -> int:
    """Net count of opening brackets in a line, ignoring strings and comments."""
    code = _STRINGS_RE.sub('""', text).split("#", 1)[0]
    return code.count("[") + code.count("{") - code.count("]") - code.count("}")


def _syntax_problem(exc: tomllib.TOMLDecodeError, text: str, filename: str) -> Problem:
    """tomllib's own message, which names line and column, placed at that line."""
    message = str(exc)
    found = re.search(r"at line (\d+)", message)
    if found:
        line: int | None = int(found.group(1))
    elif "end of document" in message:
        line = max(1, len(text.splitlines()))
    else:
        line = None
    return Problem(filename, line, f"TOML syntax error: {message}")


# --------------------------------------------------------------------------- value formatting


def _toml_key(name: str) -> str:
    return name if re.fullmatch(_BARE_KEY, name) else json.dumps(name, ensure_ascii=False)


def _toml_value(value: Any) -> str:
    """One value as TOML; floats keep a decimal point so they read back as floats."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def _show(value: Any) -> str:
    """A value as the user wrote it, for messages: numbers without a trailing .0."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    if isinstance(value, list):
        return "[" + ", ".join(_show(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{...}"
    return _toml_value(value) if isinstance(value, bool | int | float | str) else str(value)


def _describe(value: Any) -> str:
    """What a wrong value is, for 'expected X, got Y'."""
    kinds = [(bool, "boolean"), (int, "integer"), (float, "number"), (str, "string"), (list, "array")]
    for kind, name in kinds:
        if isinstance(value, kind):
            return f"{name} {_show(value)}"
    if isinstance(value, dict):
        return "a table"
    return f"{type(value).__name__} {value}"


_EXPECTED = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
             list: "an array", dict: "a table"}


def _suggest(word: str, options: Sequence[str]) -> str:
    """' (did you mean 'x'?)' for the closest option, or nothing."""
    close = difflib.get_close_matches(word, list(options), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _dotted(key: Key) -> str:
    return ".".join(key)


# --------------------------------------------------------------------------- checking


class _InvalidError(Exception):
    """A single value failed its check; the checker records it and carries on."""


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _convert(value: Any, kind: type) -> Any:
    """``value`` as ``kind`` (int is accepted for float, bool is never a number)."""
    if kind is float and _is_number(value):
        if not math.isfinite(value):
            raise _InvalidError(f" = {_show(value)}: must be a finite number")
        return float(value)
    if kind is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if kind in (bool, str, list, dict) and isinstance(value, kind):
        return value
    raise _InvalidError(f": expected {_EXPECTED.get(kind, kind.__name__)}, got {_describe(value)}")


def _check_limits(value: Any, meta: typing.Mapping[str, Any]) -> None:
    """Range and choices from the field's ``setting()`` metadata."""
    lo, hi, gt, choices = meta.get("lo"), meta.get("hi"), meta.get("gt"), meta.get("choices")
    if _is_number(value):
        if gt is not None and value <= gt:
            raise _InvalidError(f" = {_show(value)}: must be > {_show(float(gt))}")
        if lo is not None and value < lo:
            raise _InvalidError(f" = {_show(value)}: must be >= {_show(float(lo))}")
        if hi is not None and value > hi:
            raise _InvalidError(f" = {_show(value)}: must be <= {_show(float(hi))}")
    if choices and value not in choices:
        raise _InvalidError(f" = {_show(value)}: must be one of {', '.join(map(repr, choices))}"
                            + _suggest(str(value), choices))


def _check_filters(values: list) -> list:
    """RealSense post-filters: known names, each once, applied in the order given."""
    for i, name in enumerate(values):
        if not isinstance(name, str):
            raise _InvalidError(f"[{i}]: expected a string, got {_describe(name)}")
        if name not in RS_FILTERS:
            raise _InvalidError(f"[{i}] = {_show(name)}: must be one of {', '.join(map(repr, RS_FILTERS))}"
                                + _suggest(name, RS_FILTERS))
        if name in values[:i]:
            raise _InvalidError(f"[{i}] = {_show(name)}: listed twice")
    return list(values)


def _check_blocks(values: list) -> list:
    """``block_x_mm = [[left, right], ...]``: pairs of finite numbers (mm), as floats."""
    out = []
    for i, pair in enumerate(values):
        if not (isinstance(pair, list) and len(pair) == 2 and all(_is_number(v) for v in pair)):
            raise _InvalidError(f"[{i}] = {_show(pair)}: expected [left, right] in mm")
        for j, v in enumerate(pair):
            if not math.isfinite(v):
                raise _InvalidError(f"[{i}][{j}] = {_show(v)}: must be a finite number")
        out.append([float(v) for v in pair])
    return out


# Element checks of list fields, by (settings dataclass, field); a list field not named here takes any array.
_LIST_CHECKS: dict[tuple[type, str], Callable[[list], list]] = {
    (SourceSettings, "filters"): _check_filters,
    (CustomPalletSettings, "block_x_mm"): _check_blocks,
}


def _custom_pallet_problems(name: str, custom: CustomPalletSettings | None) -> list[tuple[str | None, str]]:
    """A ``[pallet.custom.NAME]`` table's own checks: its name, and (once its keys are valid) its geometry, each
    problem against the key :func:`pallet_types.face_problems` says it is about."""
    problems: list[tuple[str | None, str]] = []
    if name in pallet_types.BUILTIN:
        problems.append((None, f"a custom type may not reuse the built-in name {name!r}"))
    if custom is not None:
        problems.extend((key, f"pallet type {name!r}: {why}")
                        for key, why in pallet_types.face_problems(**dataclasses.asdict(custom)))
    return problems


# Checks of a whole named table (one of a table of tables), by its dataclass: (name, the table or None when a
# key of it is missing or invalid) -> (its key at fault or None for the table, message) for each problem.
_TABLE_CHECKS: dict[type, Callable[[str, Any], list[tuple[str | None, str]]]] = {
    CustomPalletSettings: _custom_pallet_problems,
}


def _required(f: dataclasses.Field) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def _voxel_schedule_replaced(value: Any) -> str:
    """What to write instead of the removed ``icp_voxel_schedule_mm``: the one stage of it that ran."""
    message = "replaced by icp_voxel_mm (one kiss-icp voxel size, mm)"
    if not (isinstance(value, list) and value and all(_is_number(v) and math.isfinite(v) for v in value)):
        return f"{message}; only the 40 mm stage of a schedule ever ran"
    ran = float(min(value, key=lambda v: abs(v - 40.0)))    # the stage the removed refine.schedule() kept
    if ran == 40.0:
        return f"{message}; only the 40 mm stage ever ran: write icp_voxel_mm = 40 or leave it out (the default)"
    return (f"{message}; of {_show(value)} only the stage nearest 40 mm ever ran: "
            f"write icp_voxel_mm = {_show(ran)}")


# Keys that are no longer settings, with what replaced them (from the value written): a clear error, not an
# 'unknown key' that leaves the user guessing.
_REPLACED: dict[Key, Callable[[Any], str]] = {
    ("estimator", "icp_voxel_schedule_mm"): _voxel_schedule_replaced,
}

class _Checker:
    """Walks the parsed TOML against the settings dataclasses, collecting every problem."""

    def __init__(self, filename: str, lines: dict[Key, int]) -> None:
        self.filename = filename
        self.lines = lines
        self.problems: list[Problem] = []
        self.bad: set[Key] = set()           # keys that failed, so cross-field checks skip them
        self.table_names: dict[Key, set[str]] = {}  # the names in each table of tables written, valid or not

    # ---- reporting

    def line_of(self, *keys: Key) -> int | None:
        """Line of the first of ``keys`` set in the file, else of the nearest indexed parent of one.

        Exact keys win over parents so that a cross-field error points at the
        key the user wrote rather than at the section header.
        """
        for key in keys:
            if key in self.lines:
                return self.lines[key]
        for key in keys:
            for i in range(len(key) - 1, 0, -1):
                if key[:i] in self.lines:
                    return self.lines[key[:i]]
        return None

    def error(self, key: Key, message: str, *line_keys: Key) -> None:
        self.bad.add(key)
        self.problems.append(Problem(self.filename, self.line_of(key, *line_keys), message))

    def unknown(self, key: Key, options: Sequence[str], what: str = "key") -> None:
        self.error(key, f"unknown {what} {_dotted(key)!r}" + _suggest(key[-1], options))

    # ---- walking

    def check(self, data: dict[str, Any]) -> Settings:
        settings = Settings()
        sections = {f.name: f for f in dataclasses.fields(Settings)}
        for name, table in data.items():
            if name not in sections:
                self.unknown((name,), list(sections), "section" if isinstance(table, dict) else "key")
            elif not isinstance(table, dict):
                self.error((name,), f"{name}: expected a table [{name}], got {_describe(table)}")
            else:
                self.check_section(getattr(settings, name), (name,), table)
        self.cross_checks(settings)
        return settings

    def check_section(self, obj: Any, prefix: Key, table: dict[str, Any]) -> None:
        """Set each valid key of one section on its dataclass; record the rest."""
        for name, value in self.check_fields(type(obj), prefix, table).items():
            setattr(obj, name, value)

    def check_fields(self, cls: type, prefix: Key, table: dict[str, Any]) -> dict[str, Any]:
        """The keys of ``table`` that are valid fields of the dataclass ``cls``, as their typed values; every
        other key is recorded as a problem."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        types = typing.get_type_hints(cls)
        good: dict[str, Any] = {}
        for name, value in table.items():
            key = (*prefix, name)
            if name not in fields and key in _REPLACED:
                self.error(key, f"{_dotted(key)}: {_REPLACED[key](value)}")
                continue
            if name not in fields:
                self.unknown(key, list(fields))
                continue
            try:
                good[name] = self.check_value(key, value, types[name], fields[name].metadata, cls)
            except _InvalidError as exc:
                self.error(key, f"{_dotted(key)}{exc}")
        return good

    def check_value(self, key: Key, value: Any, kind: Any, meta: typing.Mapping[str, Any], owner: type) -> Any:
        """One value of a field of ``owner`` typed ``kind``: converted, its list elements and limits checked."""
        origin, args = typing.get_origin(kind) or kind, typing.get_args(kind)
        if origin is dict and len(args) == 2 and dataclasses.is_dataclass(args[1]):
            return self.check_tables(key, _convert(value, dict), args[1])
        value = _convert(value, origin)
        if isinstance(value, list) and (owner, key[-1]) in _LIST_CHECKS:
            value = _LIST_CHECKS[owner, key[-1]](value)
        _check_limits(value, meta)
        return value

    # ---- tables of tables: [pallet.custom.NAME]

    def check_tables(self, key: Key, value: dict[str, Any], cls: type) -> dict[str, Any]:
        """A table of named tables, each one a ``cls``; those with a problem are left out."""
        self.table_names[key] = set(value)
        good: dict[str, Any] = {}
        for name, table in value.items():
            sub = (*key, name)
            if not isinstance(table, dict):
                self.error(sub, f"{_dotted(sub)}: expected a table [{_dotted(sub)}], got {_describe(table)}")
                continue
            obj = self.check_table(cls, sub, table)
            if obj is not None:
                good[name] = obj
        return good

    def check_table(self, cls: type, key: Key, table: dict[str, Any]) -> Any:
        """One named table as a ``cls`` (its fields without a default are required), or None when it has a problem.

        Its whole-table check (``_TABLE_CHECKS``: a custom pallet's geometry) runs whenever every key the
        table needs is valid, even if it also has an unknown key, so that a typo does not hide a geometry
        problem until the next run.
        """
        before = len(self.problems)
        values = self.check_fields(cls, key, table)
        fields = dataclasses.fields(cls)
        missing = [f.name for f in fields if _required(f) and f.name not in table]
        if missing:
            self.error(key, f"{_dotted(key)}: missing {', '.join(missing)}")
        names = {f.name for f in fields}
        complete = not missing and all(name in values for name in table if name in names)
        obj = cls(**values) if complete else None
        for name, message in _TABLE_CHECKS[cls](key[-1], obj) if cls in _TABLE_CHECKS else ():
            sub = key if name is None else (*key, name)
            self.error(sub, f"{_dotted(sub)}: {message}")
        return obj if len(self.problems) == before else None

    # ---- cross-field checks

    def cross_checks(self, s: Settings) -> None:
        """Checks between keys; each runs only when the keys it reads were valid on their own."""
        checks = [self.check_ranges, self.check_slices, self.check_source_path, self.check_pallet_type,
                  self.check_target_index, self.check_listen]
        for check in checks:
            check(s)

    def any_bad(self, *keys: Key) -> bool:
        return any(k in self.bad or k[:1] in self.bad for k in keys)

    def check_ranges(self, s: Settings) -> None:
        lo, hi = ("estimator", "min_range_mm"), ("estimator", "max_range_mm")
        e = s.estimator
        if not self.any_bad(lo, hi) and e.min_range_mm >= e.max_range_mm:
            self.error(lo, f"estimator.min_range_mm = {_show(e.min_range_mm)}: must be < "
                           f"estimator.max_range_mm = {_show(e.max_range_mm)}", hi)

    def check_slices(self, s: Settings) -> None:
        """Consecutive depth slices must overlap by the depth a yawed pallet face spans.

        A face of width w at yaw θ spans w·sin θ in depth (:func:`slicing.min_overlap_mm`, the rule the
        estimator deepens its default slices by); with slices of depth d every s mm, some slice holds the
        whole face only if d - s >= w·sin θ, θ the yaw the search is sized for (``searched_yaw_deg``: faces
        turned further, up to ``max_yaw_deg``, are searched in the front view only).
        Only a slice depth written in the file is refused; the default one is
        deepened to fit by the estimator.
        """
        depth, step, yaw, search = (("estimator", k) for k in ("slice_depth_mm", "slice_step_mm", "max_yaw_deg",
                                                                "search_yaw_deg"))
        if self.any_bad(depth, step, yaw, search, ("pallet", "type"), ("pallet", "types"), ("pallet", "custom")):
            return
        e = s.estimator
        # the slices are sized for the searched yaw: search_yaw_deg, or max_yaw_deg where that is less
        if e.searched_yaw_deg < e.search_yaw_deg:
            search = yaw
        overlap = e.slice_depth_mm - e.slice_step_mm
        where = (depth, step, search, ("pallet", "type"))
        if overlap <= 0:
            self.error(depth, f"estimator.slice_depth_mm = {_show(e.slice_depth_mm)}: must be > "
                              f"estimator.slice_step_mm = {_show(e.slice_step_mm)} (slices must overlap)", *where)
            return
        try:
            # Several types: one set of slices serves them all, so the widest face must fit.
            pallet = max(resolve_pallet_types(s.pallet), key=lambda p: p.face_width_mm)
        except (KeyError, ValueError, TypeError):
            return                                   # reported by check_pallet_type
        spread = slicing.min_overlap_mm(pallet.face_width_mm, e.searched_yaw_deg)
        # A slice depth left at its default is deepened for the pallet type by the estimator
        # (slicing.fitted_depth_mm); one written here is what the user asked for, and is refused when too small.
        if overlap < spread and depth in self.lines:
            self.error(depth, f"estimator.slice_depth_mm - estimator.slice_step_mm = {_show(e.slice_depth_mm)} - "
                              f"{_show(e.slice_step_mm)} = {_show(overlap)} mm of overlap is less than the "
                              f"{pallet.face_width_mm:.0f} mm face of {pallet.name!r} spans in depth at "
                              f"estimator.{search[1]} = {_show(e.searched_yaw_deg)}: "
                              f"{pallet.face_width_mm:.0f}·sin({_show(e.searched_yaw_deg)}°) = {spread:.0f} mm; "
                              "raise slice_depth_mm or lower slice_step_mm", *where)

    def check_source_path(self, s: Settings) -> None:
        kind, path = ("source", "kind"), ("source", "path")
        if not self.any_bad(kind, path) and s.source.kind in ("folder", "realsense-file") and not s.source.path:
            self.error(path, f"source.path: required when source.kind = {_show(s.source.kind)}", kind)

    def check_pallet_type(self, s: Settings) -> None:
        """``type`` and each of ``types`` name a known type; ``types`` lists each once, and where both are written
        ``type`` is the first of ``types`` (the default target type). ``types`` alone sets ``type`` to its
        first, so that everything that reads one type reads the default one."""
        key, many = ("pallet", "type"), ("pallet", "types")
        if self.any_bad(key, many, ("pallet", "custom")):
            return                                   # a bad [pallet.custom.NAME] is reported where it is
        known = sorted(pallet_types.BUILTIN) + sorted(self.table_names.get(("pallet", "custom"), set()))
        choices = f"must be a built-in type ({', '.join(sorted(pallet_types.BUILTIN))}) or a [pallet.custom.NAME] table"
        if s.pallet.type not in known:
            self.error(key, f"pallet.type = {_show(s.pallet.type)}: {choices}" + _suggest(s.pallet.type, known))
        if many not in self.lines:
            return
        names = s.pallet.types
        if not names:
            return                                   # [] (what dump_toml writes for one type): type alone
        for i, name in enumerate(names):
            if not isinstance(name, str):
                self.error(many, f"pallet.types[{i}]: expected a string, got {_describe(name)}")
            elif name not in known:
                self.error(many, f"pallet.types[{i}] = {_show(name)}: {choices}" + _suggest(name, known))
            elif name in names[:i]:
                self.error(many, f"pallet.types[{i}] = {_show(name)}: listed twice")
        if key in self.lines and s.pallet.type != names[0]:
            self.error(key, f"pallet.type = {_show(s.pallet.type)} and pallet.types = {_show(names)} disagree: "
                            f"the first of pallet.types is the default target type; write pallet.type = "
                            f"{_show(names[0])} or leave it out", many)
        elif isinstance(names[0], str):
            s.pallet.type = names[0]

    def check_target_index(self, s: Settings) -> None:
        """``rule = "index"`` picks among the candidates the estimator keeps, so it must be one of them."""
        idx, most = ("target", "index"), ("estimator", "max_candidates")
        if (not self.any_bad(idx, most, ("target", "rule")) and s.target.rule == "index"
                and s.target.index >= s.estimator.max_candidates):
            self.error(idx, f"target.index = {s.target.index}: must be < estimator.max_candidates = "
                            f"{s.estimator.max_candidates} when target.rule = \"index\"", most)

    def check_listen(self, s: Settings) -> None:
        """``[diagnostics] listen`` must parse as an address (whether it can be bound is known only at start)."""
        key = ("diagnostics", "listen")
        if self.any_bad(key):
            return
        try:
            parse_listen(s.diagnostics.listen)
        except ValueError as exc:
            self.error(key, f"diagnostics.listen = {_show(s.diagnostics.listen)}: {exc}")
