"""A run's whole configuration (:class:`Config`), read from a file and ``--set`` overrides.

A config file (JSON or TOML) holds the scenario keys at top level and the run options in the
tables ``train``, ``adapt``, ``plan``, ``online``, ``solver``, ``layouts``, ``highway`` and ``sumo``; unknown keys are
refused.
Values are checked against their defaults' types here, and validated once (:meth:`Config.validate`).
"""
from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field, fields
from typing import Any

from .goal import goal_from_raw, goal_plain
from .highway import HighwayConfig
from .layouts import LayoutsConfig
from .options import AdaptConfig, OnlineConfig, PlanConfig, SolverConfig, TrainConfig, step_limit
from .scenario import ConfigError, Costs, DriverType, ScenarioConfig, finite
from .sumo import SumoConfig


@dataclass(frozen=True)
class Config:
    """Everything a run needs: the scenario and the options of each stage."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    adapt: AdaptConfig = field(default_factory=AdaptConfig)
    plan: PlanConfig = field(default_factory=PlanConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    layouts: LayoutsConfig = field(default_factory=LayoutsConfig)
    highway: HighwayConfig = field(default_factory=HighwayConfig)
    sumo: SumoConfig = field(default_factory=SumoConfig)

    def validate(self) -> "Config":
        """Raise :class:`ConfigError` on the first invalid value (each table's own checks, then the
        checks that join two tables); return self."""
        for part in (self.scenario, self.train, self.adapt, self.plan, self.online, self.solver, self.layouts,
                     self.highway, self.sumo):
            part.validate()
        alpha = self.adapt.residual_alpha
        if finite(alpha) and alpha * self.train.residual_penalty >= 2:  # r <- (1 - alpha penalty) r - ...
            raise ConfigError(f"adapt.residual_alpha {alpha:g} x train.residual_penalty "
                              f"{self.train.residual_penalty:g} "
                              "must be below 2, or each step on r overshoots 0 by more than it started and diverges")
        if self.adapt.held_out_trees + self.adapt.trees > self.train.trees_per_type:
            raise ConfigError(f"adapt.held_out_trees: {self.adapt.held_out_trees} + adapt.trees "
                              f"{self.adapt.trees} must not exceed train.trees_per_type {self.train.trees_per_type}")
        if self.layouts.active and self.train.model == "tabular" and (self.layouts.count or self.scenario.traffic):
            raise ConfigError("layouts: the tabular model's per-(x, a, b) table belongs to one layout at one step "
                              "(SPEC 14); draw trees on other layouts with train.model = 'features' or 'residual'")
        if self.layouts.count and not all(d.has_coefficients for d in self.scenario.driver_types):
            raise ConfigError("layouts.count: a driver given by her utility table has it for one layout only; "
                              "random layouts need drivers given by coefficients")
        if self.layouts.count and max(self.layouts.speeds) >= self.scenario.velocities:
            raise ConfigError(f"layouts.speeds: {list(self.layouts.speeds)} has a vehicle faster than the scenario's "
                              f"speeds (v in 0..{self.scenario.velocities - 1})")
        return self

    @property
    def step_limit(self) -> int:
        """The step limit of one drive (``plan.max_steps``, or from the road's length)."""
        return step_limit(self.plan, self.scenario)

    def to_dict(self) -> dict:
        """Plain nested dict in the file layout (scenario keys at top level)."""
        d = _plain(dataclasses.asdict(self.scenario))
        d["goal"] = goal_plain(self.scenario.goal)
        if not d["lane_extents"]:  # every lane over the whole road: written as before the key existed
            del d["lane_extents"]
        for t in d["driver_types"]:  # a type without a start state is written as before starts existed
            if t["start"] is None:
                del t["start"]
            if t["sigma"] is None:  # likewise a type with the scenario's sigma (SPEC 17)
                del t["sigma"]
            if t["utility"] is None:
                del t["utility"]
            else:  # a driver given by her table has no coefficients
                for k in ("c1", "c2", "c3", "c4"):
                    del t[k]
        for name in SECTIONS:
            d[name] = _plain(dataclasses.asdict(getattr(self, name)))
        return d


SECTIONS = ("train", "adapt", "plan", "online", "solver", "layouts", "highway", "sumo")
"""The option tables of a config file, besides the scenario keys."""

# --------------------------------------------------------------------------- loading

def _plain(obj):
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def _tuplify(v):
    if isinstance(v, list):
        return tuple(_tuplify(x) for x in v)
    return v


_FLOAT_FIELDS = {"terminal_reward", "lam", "gamma", "alpha", "beta", "init_noise", "c3", "c4", "features_alpha",
                 "features_beta", "features_init", "trust_region", "residual_alpha", "residual_beta",
                 "residual_penalty",
                 "tolerance", "lp_from"}


def _coerce(section: str, key: str, value, default):
    """Check a raw value against the type of its default; return it converted."""
    where = f"{section}{key}"
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if isinstance(default, int) and key not in _FLOAT_FIELDS:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if isinstance(default, float) or key in _FLOAT_FIELDS:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        flat = []
        for v in value:
            items = v if isinstance(v, (list, tuple)) else [v]
            for x in items:
                if isinstance(x, bool) or not isinstance(x, (int, float)):
                    raise ConfigError(f"{where}: expected numbers, got {x!r}")
            flat.append(v)
        return _tuplify(list(value))
    return value


def _costs_from(where: str, raw, named: bool = False) -> dict:
    """Cost coefficients {c1, c2, c3, c4} of a table (c3, c4 default to 10 and 0)."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a table with keys c1, c2, c3, c4, got {raw!r}")
    allowed = {"c1", "c2", "c3", "c4"} | ({"name", "start", "utility", "sigma"} if named else set())
    unknown = set(raw) - allowed
    if unknown:
        raise ConfigError(f"{where}: unknown key {sorted(unknown)[0]!r} (allowed: {', '.join(sorted(allowed))})")
    for k in ("c1", "c2"):
        if k not in raw:
            raise ConfigError(f"{where}.{k}: missing")
    base = Costs()
    return {k: _coerce(where + ".", k, raw[k], getattr(base, k)) if k in raw else getattr(base, k)
            for k in ("c1", "c2", "c3", "c4")}


def _section_from(section: str, cls, raw: dict, base):
    if not isinstance(raw, dict):
        raise ConfigError(f"{section}: expected a table, got {raw!r}")
    names = {f.name for f in fields(cls)}
    unknown = set(raw) - names
    if unknown:
        raise ConfigError(f"{section}: unknown key {sorted(unknown)[0]!r} (allowed: {', '.join(sorted(names))})")
    vals = {k: _coerce(section + ".", k, v, getattr(base, k)) for k, v in raw.items()}
    return dataclasses.replace(base, **vals)


def _driver_utility(where: str, d: dict, root: str | None) -> str:
    """The absolute path of a driver's ``utility`` file (relative paths: from ``root``, the config
    file's folder, else the working directory); she then gives no coefficients."""
    mixed = sorted(k for k in ("c1", "c2", "c3", "c4") if k in d)
    if mixed:
        raise ConfigError(f"{where}: give either utility or coefficients, not both (remove {mixed[0]})")
    path = d["utility"]
    if not isinstance(path, str) or not path:
        raise ConfigError(f"{where}.utility: expected a file name (.pt or .npy), got {path!r}")
    return os.path.abspath(os.path.join(root or os.getcwd(), os.path.expanduser(path)))


def config_from_dict(raw: dict, base: Config | None = None, root: str | None = None) -> Config:
    """Build a validated :class:`Config` from the file layout, starting from ``base`` (defaults).

    ``root``: the folder relative ``utility`` files of driver types are found from (the config
    file's folder; default the working directory)."""
    base = base or Config()
    if not isinstance(raw, dict):
        raise ConfigError("config: expected a table of keys at top level")
    raw = dict(raw)
    sections = {}
    for name, cls in (("train", TrainConfig), ("adapt", AdaptConfig), ("plan", PlanConfig), ("online", OnlineConfig),
                      ("solver", SolverConfig), ("layouts", LayoutsConfig), ("highway", HighwayConfig),
                      ("sumo", SumoConfig)):
        sections[name] = _section_from(name, cls, raw.pop(name), getattr(base, name)) if name in raw \
            else getattr(base, name)
    sc = base.scenario
    names = {f.name for f in fields(ScenarioConfig)}
    unknown = set(raw) - names
    if unknown:
        raise ConfigError(f"unknown key {sorted(unknown)[0]!r} (scenario keys: {', '.join(sorted(names))}; "
                          f"tables: {', '.join(SECTIONS)})")
    vals = {}
    for k, v in raw.items():
        if k == "leader_costs":
            vals[k] = Costs(**_costs_from("leader_costs", v))
        elif k == "driver_types":
            if not isinstance(v, (list, tuple)):
                raise ConfigError(f"driver_types: expected a list of tables, got {v!r}")
            types = []
            for i, d in enumerate(v):
                if isinstance(d, dict) and "utility" in d:
                    utility = _driver_utility(f"driver_types[{i}]", d, root)
                    c = _costs_from(f"driver_types[{i}]", {"c1": (), "c2": (), **d}, named=True)
                else:
                    utility, c = None, _costs_from(f"driver_types[{i}]", d, named=True)
                name = d.get("name", f"type {i + 1}")
                if not isinstance(name, str):
                    raise ConfigError(f"driver_types[{i}].name: expected a string, got {name!r}")
                start = d.get("start")
                if start is not None:
                    if not isinstance(start, (list, tuple)) or len(start) != 3 or \
                            any(isinstance(x, bool) or not isinstance(x, int) for x in start):
                        raise ConfigError(f"driver_types[{i}].start: expected [p, y, v] (three integers), got "
                                          f"{start!r}")
                    start = tuple(start)
                sig = d.get("sigma")
                if sig is not None:
                    if not isinstance(sig, (list, tuple)) or \
                            any(isinstance(x, bool) or not isinstance(x, int) for x in sig):
                        raise ConfigError(f"driver_types[{i}].sigma: expected a list of 0s and 1s, got {sig!r}")
                    sig = tuple(sig)
                types.append(DriverType(name, **c, start=start, utility=utility, sigma=sig))
            vals[k] = tuple(types)
        elif k == "goal":
            vals[k] = goal_from_raw(v)
        else:
            vals[k] = _coerce("", k, v, getattr(sc, k))
    scenario = dataclasses.replace(sc, **vals)
    cfg = Config(scenario=scenario, **sections)
    return cfg.validate()


def config_from_json_dict(d: dict) -> Config:
    """Inverse of :meth:`Config.to_dict` (used by checkpoints and data files). A file written before
    a key existed gets the behaviour it was made with: ``crash_cost = "paper"``, ``plan.terminal_value
    = "none"`` (before the defaults for roads longer than the horizon), ``adapt.plan_choice = "adapted"``
    (before adaptation that does not hurt)."""
    d = dict(d)
    d.setdefault("crash_cost", "paper")
    if isinstance(d.get("plan"), dict):
        d["plan"] = {"terminal_value": "none", **d["plan"]}
    if isinstance(d.get("adapt"), dict):
        d["adapt"] = {"plan_choice": "adapted", **d["adapt"]}
    return config_from_dict(d, Config())


def load_config(path: str | os.PathLike | None = None, overrides: list[str] | None = None,
                base: Config | None = None) -> Config:
    """Load a JSON or TOML config file (or the defaults) and apply ``KEY=VALUE`` overrides.

    An override's KEY is a scenario key (``lam=5``) or ``table.key`` (``train.alpha=0.02``);
    VALUE is parsed as JSON where it can be (``sigma=[1,0,1,0,0]``), else taken as a string.
    ``base``: what the file and the overrides change (default: the defaults).
    """
    raw: dict[str, Any] = {}
    if path is not None:
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise ConfigError(f"config file {path!r} does not exist")
        try:
            if path.endswith(".toml"):
                import tomllib
                with open(path, "rb") as f:
                    raw = tomllib.load(f)
            else:
                with open(path) as f:
                    raw = json.load(f)
        except (ValueError, OSError) as e:  # JSONDecodeError and TOMLDecodeError are ValueErrors
            raise ConfigError(f"config file {path!r} could not be parsed: {str(e).splitlines()[0]}") from None
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected KEY=VALUE")
        key, text = item.split("=", 1)
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        parts = key.strip().split(".")
        if len(parts) == 1:
            raw[parts[0]] = value
        elif len(parts) == 2 and parts[0] in SECTIONS:
            raw.setdefault(parts[0], {})
            if not isinstance(raw[parts[0]], dict):
                raise ConfigError(f"{parts[0]}: expected a table")
            raw[parts[0]][parts[1]] = value
        else:
            raise ConfigError(f"override {item!r}: KEY must be a scenario key or train.KEY / adapt.KEY / plan.KEY / "
                              "online.KEY / solver.KEY / layouts.KEY / highway.KEY / sumo.KEY")
    return config_from_dict(raw, base, root=os.path.dirname(os.path.abspath(path)) if path is not None else None)
