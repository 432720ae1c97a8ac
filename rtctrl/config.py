"""YAML configuration -> frozen, typed, validated dataclasses.

Each subsystem owns the dataclass of its section (``robot`` in
:mod:`rtctrl.model.params`, ``loop`` in :mod:`rtctrl.loop.settings`, ...);
this module assembles them into :class:`Config` and validates generically:

* every field is declared with :func:`setting`, which carries its unit, its
  documentation and its range (``gt``, ``ge``, ``lt``, ``le``, ``choices``);
* unknown keys, wrong types and out-of-range values raise
  :class:`~rtctrl.errors.ConfigError` naming the dotted key path;
* a section may define ``validate(self)`` for cross-field rules, and
  :func:`_check_whole` holds the rules that span sections.

Nothing is half-applied: a config is either fully valid or not built at all.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import stat
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import yaml

from rtctrl.errors import ConfigError, RtctrlError

# --------------------------------------------------------------------------- sections
from drivers.settings import DrivesConfig  # noqa: E402
from rtctrl.aniso.settings import DesignConfig  # noqa: E402
from rtctrl.control.settings import ControllerConfig  # noqa: E402
from rtctrl.loop.settings import LoopConfig  # noqa: E402
from rtctrl.model.params import RobotParams  # noqa: E402
from rtctrl.model.settings import DisturbanceConfig, TrajectoryConfig  # noqa: E402
from rtctrl.recording.settings import RecordingConfig  # noqa: E402
from rtctrl.telemetry.settings import FoxgloveConfig, TelemetryConfig  # noqa: E402
from sim_hw.settings import PlantConfig  # noqa: E402


@dataclass(frozen=True)
class Config:
    """The whole resolved configuration; one attribute per YAML section."""

    robot: RobotParams = field(default_factory=RobotParams)
    plant: PlantConfig = field(default_factory=PlantConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    design: DesignConfig = field(default_factory=DesignConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    drives: DrivesConfig = field(default_factory=DrivesConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    foxglove: FoxgloveConfig = field(default_factory=FoxgloveConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (tuples as lists), e.g. for metadata records."""
        return _plain(dataclasses.asdict(self))

    def digest(self, *sections: str) -> str:
        """SHA-256 of the named sections (all when none), stable across runs."""
        data = self.to_dict()
        chosen = {name: data[name] for name in (sections or data)}
        text = json.dumps(chosen, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


# --------------------------------------------------------------------------- YAML
#: Largest configuration file read (bytes): a configuration is a few kB.
MAX_FILE_BYTES = 1 << 20
#: Deepest nesting of mappings / lists accepted (the schema needs 3).
MAX_DEPTH = 16

# YAML 1.1 reads 1e-3 (no dot) as a string; a configuration means the number.
_FLOAT = re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                        |[-+]?\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                        |[-+]?\.(?:inf|Inf|INF)
                        |\.(?:nan|NaN|NAN))$""", re.X)


_SafeLoader: Any = getattr(yaml, "CSafeLoader", yaml.SafeLoader)   # libyaml when present: 10x faster


class _ConfigLoader(_SafeLoader):
    """The safe YAML loader for configurations: ``1e-3`` is a float and a duplicate key is
    refused (aliases and deep nesting are refused before, by :func:`_check_events`)."""

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if isinstance(key, (list, dict)):              # YAML's "? [a, b]" complex keys: no key path
                raise yaml.YAMLError(f"line {key_node.start_mark.line + 1}: a key must be a name, got {key!r}")
            if key in seen or key == "<<":
                what = "merge keys (<<) are" if key == "<<" else f"duplicate key {key!r} is"
                raise yaml.YAMLError(f"line {key_node.start_mark.line + 1}: {what} not allowed")
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


_ConfigLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT, list("-+0123456789."))


def _check_events(text: str) -> None:
    """Refuse aliases (a billion-laughs file never expands) and nesting deeper than
    :data:`MAX_DEPTH` (no recursion bomb), from the parser's events, before anything is built."""
    depth = 0
    for event in yaml.parse(text, Loader=_SafeLoader):
        line = event.start_mark.line + 1 if event.start_mark is not None else "?"
        if isinstance(event, yaml.AliasEvent):
            raise yaml.YAMLError(f"line {line}: YAML aliases (*{event.anchor}) are not allowed in a configuration")
        if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            depth += 1
            if depth > MAX_DEPTH:
                raise yaml.YAMLError(f"line {line}: nested deeper than {MAX_DEPTH} levels")
        elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            depth -= 1


def parse_yaml(text: str, where: str) -> Any:
    """Parse configuration YAML ``text`` (``where`` names it in errors) with :class:`_ConfigLoader`."""
    try:
        _check_events(text)
        return yaml.load(text, Loader=_ConfigLoader)   # noqa: S506 - a SafeLoader
    except (yaml.YAMLError, ValueError, RecursionError) as exc:
        raise ConfigError("", f"{where}: invalid YAML: {exc}".replace("\n", " ")) from None


def read_text(path: str | Path) -> str:
    """The text of a configuration file: a regular file of at most :data:`MAX_FILE_BYTES`, UTF-8."""
    p = Path(path)
    try:
        st = os.stat(p)
    except OSError as exc:
        raise ConfigError("", f"cannot read config file {p}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError("", f"cannot read config file {p}: not a regular file")
    if st.st_size > MAX_FILE_BYTES:
        raise ConfigError("", f"config file {p} is {st.st_size} bytes, more than {MAX_FILE_BYTES}")
    try:
        with open(p, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError("", f"cannot read config file {p}: {exc.strerror}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError("", f"{p}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})") from None


# --------------------------------------------------------------------------- loading
def default() -> Config:
    """The built-in defaults (identical to ``config/default.yaml``)."""
    cfg = Config()
    _check_whole(cfg)
    return cfg


#: The configurations shipped with the package (``default.yaml``, ``hil-virtual.yaml``, the zenoh
#: JSON5 files ...): the repository's ``config/`` folder, which the wheel carries as the package data
#: ``rtctrl/configs`` (in a checkout ``rtctrl/configs`` is a symlink to ``../config``).
SHIPPED = Path(__file__).resolve().parent / "configs"

#: Keys holding a file path: a relative one in a configuration file is relative to that file's
#: folder (so a shipped config loaded by name, or a copy made by ``rtctrl config init``, finds the
#: files beside it); in a ``--set`` override it is relative to the working directory.
FILE_KEYS = ("telemetry.zenoh_config", "drives.eds")


def shipped_names() -> list[str]:
    """The names of the shipped configurations: the stems of the shipped ``*.yaml`` files."""
    return sorted(p.stem for p in SHIPPED.glob("*.yaml"))


def resolve(name_or_path: str | Path) -> Path:
    """The configuration file ``name_or_path`` names: an existing file, or anything that looks
    like a path (a folder part or a suffix), as it is; else the shipped ``<name>.yaml``
    (``default``, ``hil-virtual``, ``hil-udp``, ``socketcan``). Raises :class:`ConfigError` for a
    bare name that is neither a file nor shipped."""
    p = Path(name_or_path)
    if p.is_file() or p.suffix or len(p.parts) != 1:
        return p
    shipped = SHIPPED / f"{p.name}.yaml"
    if shipped.is_file():
        return shipped
    raise ConfigError("", f"no config file {p} and no shipped config of that name "
                          f"(shipped: {', '.join(shipped_names())})")


def load(path: str | Path | None, overrides: Iterable[str] = ()) -> Config:
    """Load and validate a YAML file, then apply ``key.path=value`` overrides.

    ``path`` None means the built-in defaults; a path, or the name of a shipped configuration
    (:func:`resolve`). Relative paths of :data:`FILE_KEYS` in the file are taken relative to the
    file's folder. Override values are parsed as
    YAML scalars/lists (``--set loop.period=0.001``, ``--set drives.backend=sim``).
    Raises :class:`ConfigError` naming the offending key.
    """
    data: dict[str, Any] = {}
    if path is not None:
        p = resolve(path)
        loaded = parse_yaml(read_text(p), str(p))
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError("", f"{p}: top level must be a mapping of sections")
        data = loaded
        _relative_to(data, p.parent)
    for item in overrides:
        _apply_override(data, item)
    cfg = _build(Config, data, "")
    _check_whole(cfg)
    return cfg


def with_value(cfg: Config, key: str, value: Any, label: str = "") -> Config:
    """``cfg`` with the dotted ``key`` set to ``value``, validated as a ``--set`` would be.

    ``label`` names the value in an error instead of the key (a command-line option such
    as ``--duration``).
    """
    data = cfg.to_dict()
    node = data
    *parents, leaf = key.split(".")
    for part in parents:
        node = node[part]
    node[leaf] = value
    try:
        new = _build(Config, data, "")
        _check_whole(new)
    except ConfigError as exc:
        if label and exc.key == key:
            raise ConfigError(label, exc.reason) from None
        raise
    return new


def _relative_to(data: dict[str, Any], folder: Path) -> None:
    """Join the relative paths of :data:`FILE_KEYS` in ``data`` (a file's sections) to ``folder``."""
    for key in FILE_KEYS:
        section, leaf = key.split(".")
        node = data.get(section)
        if not isinstance(node, dict):
            continue
        value = node.get(leaf)
        if isinstance(value, str) and value.strip() and not Path(value).expanduser().is_absolute():
            node[leaf] = str(folder / value)


def _apply_override(data: dict[str, Any], item: str) -> None:
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(key or item, f"override must look like key.path=value, got {item!r}")
    try:
        value = parse_yaml(raw, key) if raw.strip() else ""
    except ConfigError:
        value = raw
    parts = key.split(".")
    node = data
    for i, part in enumerate(parts[:-1]):
        child = node.get(part)
        if child is None:  # an absent or empty section
            child = node[part] = {}
        if not isinstance(child, dict):
            raise ConfigError(".".join(parts[: i + 1]), "is not a section, cannot set a key below it")
        node = child
    node[parts[-1]] = value


def _build(cls: type, data: Any, path: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(path, f"must be a mapping of keys, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(_join(path, str(key)), f"unknown key (known keys: {known})")
    hints = typing.get_type_hints(cls)
    values = {}
    for name, f in fields.items():
        if name in data:
            values[name] = _convert(hints[name], data[name], _join(path, name), f.metadata)
    try:
        obj = cls(**values)
    except ConfigError as exc:
        raise exc.under(path) if path else exc
    validate = getattr(obj, "validate", None)
    if validate is not None:
        try:
            validate()
        except ConfigError as exc:
            raise exc.under(path) if path else exc
    return obj


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def _convert(tp: Any, value: Any, path: str, meta: Any) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None and type(None) in typing.get_args(tp):
            return None
        if str in options and len(options) > 1:
            # a number or a word (design.a: auto): the word one of the choices, the number in range
            if isinstance(value, str):
                return _scalar(str, value, path, meta)
            return _scalar(options[0], value, path, {**meta, "choices": None})
        return _convert(options[0], value, path, meta)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _build(tp, {} if value is None else value, path)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(path, f"must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            item_tp = args[0]
        else:
            if len(value) != len(args):
                raise ConfigError(path, f"must have {len(args)} elements, got {len(value)}")
            item_tp = None
        items = []
        for i, v in enumerate(value):
            items.append(_scalar(item_tp or args[i], v, f"{path}[{i}]", meta))
        return tuple(items)
    return _scalar(tp, value, path, meta)


def _scalar(tp: Any, value: Any, path: str, meta: Any) -> Any:
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, f"must be true or false, got {value!r}")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(path, f"must be an integer, got {value!r}")
        if abs(value) >= 2**63:
            raise ConfigError(path, f"must be an integer below 2^63, got one of {value.bit_length()} bits")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(path, f"must be a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:                        # an integer of 309 digits or more
            raise ConfigError(path, f"must be a finite number, got an integer of {value.bit_length()} bits") from None
        if value != value or value in (float("inf"), float("-inf")):
            raise ConfigError(path, f"must be a finite number, got {value!r}")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(path, f"must be a string, got {value!r}")
        if "\0" in value:
            raise ConfigError(path, f"must not contain a NUL character, got {value!r}")
    _check_range(value, path, meta)
    return value


def _check_range(value: Any, path: str, meta: Any) -> None:
    """Apply a field's declared range; also used for defaults by the tests."""
    if not meta:
        return
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(path, f"must be one of {', '.join(map(str, choices))}; got {value!r}")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    for bound, ok, word in (("gt", lambda v, b: v > b, ">"), ("ge", lambda v, b: v >= b, ">="),
                            ("lt", lambda v, b: v < b, "<"), ("le", lambda v, b: v <= b, "<=")):
        b = meta.get(bound)
        if b is not None and not ok(value, b):
            raise ConfigError(path, f"must be {word} {b:g}, got {value:g}")


def _check_whole(cfg: Config) -> None:
    """Rules that span sections: the reference inside the workspace, the bus budget."""
    from drivers.canopen402.bus import check_cob_ids
    from drivers.canopen402.bus import check_config as check_bus
    from drivers.settings import check_timeouts
    from rtctrl.model import Robot
    from rtctrl.model.trajectory import Reference

    try:
        robot = Robot(cfg.robot)
    except RtctrlError as exc:                       # e.g. a sin_beta_min that makes the home pose singular
        raise ConfigError("robot", str(exc)) from None
    ref = Reference(cfg.trajectory)
    try:
        robot.check_workspace(ref.path_points())
    except RtctrlError as exc:
        raise ConfigError("trajectory", f"leaves the workspace: {exc}") from None
    check_timeouts(cfg.drives, cfg.loop.period, cfg.loop.max_command_age)
    check_cob_ids(cfg.drives)
    try:
        check_bus(cfg.drives, cfg.loop.period)
    except RtctrlError as exc:
        raise ConfigError("loop.period", str(exc)) from None


def describe_fields(cls: type = Config, prefix: str = "") -> list[tuple[str, Any, str, str]]:
    """(key path, default, unit, doc) of every leaf key, for docs and tests."""
    rows = []
    inst = cls()
    for f in dataclasses.fields(cls):
        path = _join(prefix, f.name)
        value = getattr(inst, f.name)
        if dataclasses.is_dataclass(value):
            rows.extend(describe_fields(type(value), path))
        else:
            rows.append((path, value, f.metadata.get("unit", ""), f.metadata.get("doc", "")))
    return rows
