"""A sweep's grid: ``--grid KEY=V1,V2,...`` axes, the rows they span and their validated configs.

A key is a ``RunConfig`` field, or a dotted path into one of its JSON objects
(``plant_scale.mass``, ``wind.mean``, ``controller_options.noise_scale``). Values are JSON, split
at the commas outside brackets, braces and strings, so ``wind.mean=[0,0,0],[3,0,0]`` is two
values. Every row's config is built and validated (``RunConfig.from_dict``, the controller's
options) before anything runs: a bad key or value is one line, ``UserError``.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from .errors import UserError

# Row settings the sweep owns: a grid over them would clash with its own axes.
OWN_KEYS = ("scenario", "controller", "model", "seed")


def json_value(text: str):
    """A JSON value, or the text itself (so ``estimator=enkf`` needs no quotes)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def split_top_level(text: str) -> list[str]:
    """``text`` split at the commas outside [...], {...} and "..." (JSON's nesting)."""
    parts, depth, start, quoted, escaped = [], 0, 0, False, False
    for i, ch in enumerate(text):
        if quoted:                 # inside a string: only its closing quote matters
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                quoted = False
            continue
        if ch == '"':
            quoted = True
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [p.strip() for p in parts]


def parse_grid_items(items: list[str]) -> dict[str, list]:
    """``KEY=V1,V2,...`` items -> {key: [values]}, in the order given."""
    from .config import RunConfig
    fields = {f.name for f in dataclasses.fields(RunConfig)}
    axes: dict[str, list] = {}
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip()
        if not sep or not key or not values.strip():
            raise UserError(f"--grid expects KEY=V1,V2,..., got {item!r}")
        top = key.split(".")[0]
        if top not in fields:
            raise UserError(f"--grid: unknown configuration key {top!r} in {item!r}")
        if top in OWN_KEYS:
            raise UserError(f"--grid: {top!r} has its own option (--{top}s); not a grid key")
        if key in axes:
            raise UserError(f"--grid: {key!r} given twice")
        parts = split_top_level(values)
        if any(not p for p in parts):
            raise UserError(f"--grid: an empty value in {item!r}")
        axes[key] = [json_value(p) for p in parts]
    return axes


def set_dotted(settings: dict, key: str, value) -> None:
    """``settings[a][b]... = value`` for ``key`` "a.b...", copying the objects on the way (the
    base config's objects are shared between rows)."""
    head, *rest = key.split(".")
    if not rest:
        settings[head] = value
        return
    inner = settings.get(head)
    if inner is None:
        inner = {}
    if not isinstance(inner, dict):
        raise UserError(f"{head} is {inner!r}, not an object: {key!r} cannot reach into it")
    inner = dict(inner)
    set_dotted(inner, ".".join(rest), value)
    settings[head] = inner


@dataclass
class SweepSpec:
    scenarios: list[str]
    controllers: list[str]
    seeds: int = 1
    models: list[str | None] = field(default_factory=lambda: [None])   # None: the scenario's
    grid: dict[str, list] = field(default_factory=dict)
    duration: float | None = None
    ensemble: int | None = None
    settings: dict = field(default_factory=dict)       # every row's keys (--set KEY=VALUE)
    options: dict = field(default_factory=dict)        # controller -> its controller_options

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class Row:
    """One run of the sweep: its labels, its config and its folder's name."""

    scenario: str
    controller: str
    model: str
    seed: int
    grid: dict
    config: object          # RunConfig
    name: str

    def labels(self) -> dict:
        return {"scenario": self.scenario, "controller": self.controller, "model": self.model,
                "seed": self.seed, "grid": dict(self.grid)}


def plan_rows(spec: SweepSpec) -> list[Row]:
    """Every row, in order scenario, model, controller, grid point, seed, with its config built
    and validated; ``UserError`` (one line, naming the row) on the first bad one."""
    from .config import RunConfig
    from .controllers import CONTROLLERS, check_options
    from .scenarios import SCENARIOS, default_config
    for what, names, known in (("scenarios", spec.scenarios, SCENARIOS),
                               ("controllers", spec.controllers, CONTROLLERS)):
        if not names:
            raise UserError(f"sweep: give at least one of --{what}")
        bad = [n for n in names if n not in known]
        if bad:
            raise UserError(f"sweep: unknown {what[:-1]} {bad[0]!r}; choose from: "
                            f"{', '.join(known)}")
        if len(set(names)) != len(names):
            raise UserError(f"sweep: --{what} lists a name twice")
    extra = sorted(set(spec.options) - set(spec.controllers))
    if extra:
        raise UserError(f"sweep: options given for {', '.join(extra)}, which is not in "
                        "--controllers")
    if isinstance(spec.seeds, bool) or not isinstance(spec.seeds, int) or spec.seeds < 1:
        raise UserError(f"sweep: --seeds must be an integer >= 1, got {spec.seeds!r}")
    rows, names = [], set()
    points = list(itertools.product(*spec.grid.values()))
    for scen, model, ctrl in itertools.product(spec.scenarios, spec.models, spec.controllers):
        base = default_config(scen).to_dict()
        if model:
            if not Path(model).is_file():
                raise UserError(f"sweep: --models: {model}: no such file")
            base["model"] = str(Path(model).resolve())
        for key in ("duration", "ensemble"):
            if getattr(spec, key) is not None:
                base[key] = getattr(spec, key)
        for key, value in spec.settings.items():
            set_dotted(base, key, value)
        base.update(record=False, figures=False, controller=ctrl)
        if ctrl in spec.options:
            base["controller_options"] = {**base.get("controller_options", {}),
                                          **spec.options[ctrl]}
        for point in points:
            grid = dict(zip(spec.grid, point))
            settings = dict(base)
            for key, value in grid.items():
                set_dotted(settings, key, value)
            for seed in range(spec.seeds):
                label = f"{scen} {ctrl} seed {seed}" + "".join(
                    f" {k}={json.dumps(v)}" for k, v in grid.items())
                try:
                    cfg = RunConfig.from_dict({**settings, "seed": seed})
                    check_options(cfg)
                except UserError as exc:
                    raise UserError(f"sweep: row {label}: {exc}") from None
                row = Row(scen, ctrl, cfg.model, seed, grid, cfg,
                          unique_name(row_name(scen, ctrl, model, seed, grid), names))
                rows.append(row)
    return rows


def row_name(scenario, controller, model, seed, grid) -> str:
    """A folder name a person can read: scenario-controller[-model]-seedK[-key=value...]."""
    parts = [scenario, controller] + ([Path(model).stem] if model else []) + [f"seed{seed}"]
    parts += [f"{key}={json.dumps(value, separators=(',', ':'))}" for key, value in grid.items()]
    return re.sub(r"[^A-Za-z0-9._=,+-]", "", "-".join(parts))[:200]


def unique_name(name: str, taken: set) -> str:
    """``name``, or ``name-2``, ``name-3``, ... where the readable names of two rows collide."""
    candidate, n = name, 1
    while candidate in taken:
        n += 1
        candidate = f"{name}-{n}"
    taken.add(candidate)
    return candidate
