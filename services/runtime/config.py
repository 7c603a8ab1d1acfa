"""Configuration for every service: pydantic models, TOML file < environment < ``--set`` overrides.

One TOML file can configure a whole deployment: top-level keys (``robot``, ``instance``,
``[zenoh]``, ``[clock]``) are shared, and each service reads its own table (``[haptics]``,
``[sensor]``, ...) and ignores the other services' tables. Each service declares its table: its
settings model names it (:attr:`ServiceSettings.section`) and the package registers the model
under that name (entry points ``t2h.settings`` in pyproject.toml), so :func:`known_sections`
knows every service's table without this module naming any.

Environment variables: ``T2H_<PATH>`` with ``__`` between levels, e.g. ``T2H_ZENOH__MODE=client``,
``T2H_HAPTICS__ALPHA=500``. Command line: ``--set haptics.alpha=500``. Values are parsed as TOML
values (``500``, ``true``, ``["tcp/10.0.0.2:7447"]``, ``"text"``); anything that does not parse as
TOML is taken as a plain string.
"""
from __future__ import annotations

import json
import os
import re
import tomllib
import types
import typing
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import pydantic
from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from t2h.schemas.keys import check_id

SETTINGS_ENTRY_POINTS = "t2h.settings"


def known_sections() -> dict[str, str]:
    """Every installed service's table name -> where its settings model is (``module:Class``)."""
    from importlib.metadata import entry_points

    return {ep.name: ep.value for ep in entry_points(group=SETTINGS_ENTRY_POINTS)}


def settings_model(section: str) -> type["ServiceSettings"]:
    """The settings model of the service whose table is ``section`` (imports its module)."""
    import importlib

    where = known_sections().get(section)
    if where is None:
        raise ConfigError(f"no service has a [{section}] table")
    module, _, name = where.partition(":")
    return getattr(importlib.import_module(module), name)


def _sensor_ids(v: list[str]) -> list[str]:
    if not v:
        raise ValueError("at least one sensor id")
    if len(set(v)) != len(v):
        raise ValueError("sensor ids must be unique")
    return [check_id(i, "sensor id") for i in v]


#: A non-empty list of unique sensor ids, each a single key chunk.
SensorIds = Annotated[list[str], AfterValidator(_sensor_ids)]


class Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


#: ``zenoh.options`` paths a service may not set: they would make it a peer or a listener, whose
#: direct links bypass the router's access control (the router has its own ``[router]`` table).
_CLIENT_ONLY_PATHS = ("mode", "listen", "scouting/multicast/autoconnect", "scouting/gossip/autoconnect",
                      "transport/auth/usrpwd/password")


class ZenohConfig(Frozen):
    """How a service joins the Zenoh network: always as a client of its site's router."""

    mode: Literal["client"] = Field(
        "client", description="always 'client': peer links would bypass the router's access control "
                              "(the router's own endpoints are in [router])")
    connect: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        description="endpoints to connect to, e.g. tcp/10.0.0.2:7447 (the router)")
    multicast: bool = Field(False, description="multicast scouting for a router; off unless asked for")
    config_file: str | None = Field(None, description="a zenoh JSON5 config file applied first (TLS to a remote router)")
    user: str | None = Field(None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$",
                             description="user name for the router's user/password authentication")
    password_file: str | None = Field(
        None, description="file holding that user's password (kept out of the settings, which health and "
                          "--print-config show)")
    options: dict[str, str] = Field(
        default_factory=dict, description="raw zenoh settings, path -> JSON5 value, applied last")

    @pydantic.field_validator("options")
    @classmethod
    def _client_only(cls, v: dict[str, str]) -> dict[str, str]:
        for path in v:
            p = path.strip("/")
            if any(p == bad or p.startswith(bad + "/") for bad in _CLIENT_ONLY_PATHS):
                raise ValueError(f"zenoh.options[{path!r}] is not allowed: services are clients of a router "
                                 "(no peer mode, no listeners) and read a password only from zenoh.password_file")
        return v

    @pydantic.model_validator(mode="after")
    def _user_and_password(self):
        if (self.user is None) != (self.password_file is None):
            raise ValueError("zenoh.user and zenoh.password_file go together")
        return self


class ClockConfig(Frozen):
    """One clock for every service, so the whole system can run faster than real time."""

    speed: float = Field(1.0, gt=0.0, le=100.0, description="time speed factor [-] (1 = real time)")
    epoch_ns: int = Field(0, ge=0, description="shared start of simulated time [ns]; 0 = wall clock")

    @pydantic.model_validator(mode="after")
    def _epoch_with_speed(self):
        # Simulated stamps are epoch + (wall - epoch) * speed: with epoch 0 and speed != 1 they would
        # extrapolate from 1970 (and overflow int64 at speed >~ 5), and no two processes would agree.
        if self.speed != 1.0 and self.epoch_ns == 0:
            raise ValueError("clock.speed != 1 needs clock.epoch_ns: the same start time in every process, "
                             "e.g. --set clock.epoch_ns=$(date +%s%N)")
        return self


class ServiceSettings(Frozen):
    """Settings shared by every service. A service's model adds its own table as one field and
    names it in ``section``."""

    section: ClassVar[str | None] = None

    robot: str = Field("panda", pattern=r"^[a-z0-9_]{1,64}$", description="robot id (first key chunk after t2h/)")
    instance: str = Field("", pattern=r"^[a-z0-9_]{0,64}$", description="instance id; default = service name")
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="log level")
    health_rate_hz: float = Field(1.0, gt=0.0, le=100.0, description="health publication rate [Hz]")
    health_file: str = Field("", max_length=4096, description="file rewritten at every health tick while the "
                             "service runs and reaches its router, for container healthchecks ('' = none)")
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    clock: ClockConfig = Field(default_factory=ClockConfig)


class ConfigError(ValueError):
    """Bad configuration: unknown key, wrong type or out-of-range value."""


def parse_value(raw: str) -> Any:
    """A TOML value if ``raw`` is one, else the string itself."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def _set_path(tree: dict, path: list[str], value: Any) -> None:
    node = tree
    for part in path[:-1]:
        nxt = node.get(part)
        if not isinstance(nxt, dict):
            nxt = {}
            node[part] = nxt
        node = nxt
    node[path[-1]] = value


def _field_names(model: type[BaseModel]) -> set[str]:
    return set(model.model_fields)


def load_settings(
    model: type[BaseModel],
    config_file: str | os.PathLike | None = None,
    overrides: list[str] | None = None,
    env: dict[str, str] | None = None,
) -> Any:
    """Build ``model`` from a TOML file, ``T2H_*`` environment variables and ``key=value`` overrides."""
    data: dict[str, Any] = {}
    fields = _field_names(model)
    if config_file:
        path = Path(config_file)
        try:
            raw = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {path} not found") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {path}: {exc}") from None
        others = None
        for key, value in raw.items():
            if key in fields:
                data[key] = value
                continue
            others = known_sections() if others is None else others
            if key in others and isinstance(value, dict):
                continue  # another service's table
            raise ConfigError(f"config file {path}: unknown key {key} (not a shared key nor a service's table)")
    env = os.environ if env is None else env
    for name, raw_value in sorted(env.items()):
        if not name.startswith("T2H_") or name in ("T2H_CONFIG",):
            continue
        path_parts = name[4:].lower().split("__")
        if path_parts[0] not in fields:
            continue  # another service's variable
        _set_path(data, path_parts, parse_value(raw_value))
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"--set {item}: expected key=value")
        key, raw_value = item.split("=", 1)
        parts = key.strip().split(".")
        if parts[0] not in fields:
            raise ConfigError(f"--set {key}: unknown key (see --help)")
        _set_path(data, parts, parse_value(raw_value.strip()))
    try:
        return model.model_validate(data)
    except pydantic.ValidationError as exc:
        lines = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"])
            lines.append(f"  {loc}: {err['msg']} (got {json.dumps(err.get('input'), default=str)})")
        raise ConfigError("invalid configuration:\n" + "\n".join(lines)) from None


def _type_name(annotation: Any) -> str:
    """A type as a user reads it in ``--help``: ``float``, ``list[str]``, ``tuple[float, float, float]``,
    ``str | None``, ``'a'|'b'`` (constraints left out: the description says them)."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is typing.Annotated:
        return _type_name(args[0])
    if origin is Literal:
        return "|".join(repr(a) if isinstance(a, str) else str(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " | ".join("None" if a is type(None) else _type_name(a) for a in args)
    if origin is not None:
        name = getattr(origin, "__name__", str(origin).replace("typing.", ""))
        inner = ", ".join("..." if a is Ellipsis else _type_name(a) for a in args)
        return f"{name}[{inner}]" if args else name
    if annotation is type(None):
        return "None"
    return getattr(annotation, "__name__", str(annotation).replace("typing.", ""))


def _union_models(annotation: Any) -> list[type[BaseModel]]:
    """The models of a union of models (one table, its model chosen by a discriminator), else []."""
    if typing.get_origin(annotation) is typing.Annotated:
        annotation = typing.get_args(annotation)[0]
    if typing.get_origin(annotation) not in (typing.Union, types.UnionType):
        return []
    members = typing.get_args(annotation)
    return list(members) if all(isinstance(m, type) and issubclass(m, BaseModel) for m in members) else []


#: "(paper: X)" at the end of a description: the paper's value, shown in a column of its own.
_PAPER = re.compile(r"\s*\(paper:\s*([^()]*)\)\s*$")


def paper_value(description: str | None) -> tuple[str, str | None]:
    """(description without its "(paper: X)", X) — X None where the paper gives no value."""
    text = description or ""
    m = _PAPER.search(text)
    if m is None:
        return text, None
    return text[:m.start()], m.group(1).strip()


def describe(model: type[BaseModel], prefix: str = "") -> list[str]:
    """One line per leaf option for ``--help``: ``key = default``, ``paper: X`` where the paper gives a
    value (a column of its own, taken from the description's "(paper: X)"), ``(type)  description``."""
    rows = _describe(model, prefix)
    width = min(46, max((len(r[0]) for r in rows if r[1] is not None), default=0))
    pw = min(18, max((len(f"paper: {r[1][1]}") for r in rows if r[1] is not None and r[1][1]), default=0))
    out = []
    for head, rest in rows:
        if rest is None:
            out.append(head)
            continue
        text, paper = rest
        cell = f"paper: {paper}" if paper else ""
        out.append(f"{head.ljust(width)}  {cell.ljust(pw)}  {text}".rstrip() if pw else f"{head.ljust(width)}  {text}")
    return out


def _describe(model: type[BaseModel], prefix: str = "") -> list[tuple[str, tuple[str, str | None] | None]]:
    """(``  key = default``, (``(type)  meaning``, paper value)) per leaf option; (line, None) for a
    table's own line."""
    lines: list = []
    for name, info in model.model_fields.items():
        ann = info.annotation
        key = f"{prefix}{name}"
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            lines.extend(_describe(ann, prefix=key + "."))
            continue
        members = _union_models(ann)
        if members:
            # one table whose fields depend on its discriminator (e.g. sensor.default.driver):
            # each model's fields, after the discriminator line that selects them
            lines.append((f"  {key}  (table; its {info.discriminator or 'kind'} picks the fields)  {info.description or ''}", None))
            for m in members:
                lines.extend(_describe(m, prefix=key + "."))
            continue
        args = typing.get_args(ann)
        if typing.get_origin(ann) is dict and len(args) == 2 and _union_models(args[1]):
            lines.append((f"  {key}.<id>  (table per id)  {info.description or ''}", None))
            continue
        if typing.get_origin(ann) is dict and len(args) == 2 and isinstance(args[1], type) \
                and issubclass(args[1], BaseModel):
            # a table keyed by id: list the fields one entry may set
            lines.append((f"  {key}.<id>  (table per id)  {info.description or ''}", None))
            lines.extend(_describe(args[1], prefix=key + ".<id>."))
            continue
        default = info.get_default(call_default_factory=True)
        text, paper = paper_value(info.description)
        lines.append((f"  {key} = {json.dumps(default, default=str)}", (f"({_type_name(ann)})  {text}".rstrip(), paper)))
    return lines


def dump(settings: BaseModel) -> str:
    return json.dumps(settings.model_dump(mode="json"), sort_keys=True)
