"""Parameter grids over the typed scenario, for ``python -m deploy.sweep`` (pure: no I/O, no clock).

A grid is a list of axes, each a scenario key and the values to try; its points are every
combination (the Cartesian product, first axis slowest). A key is a dotted path into
protocol/scenario.py's tree (``sensors.bearing_std_rad``, ``control.k1``, ``world.process_std``,
``landmarks`` ...) or one of the derived keys of :data:`DERIVED` (``landmarks.count``,
``robots.n``, ``robots.formation``). A scalar given for a fixed-length list of numbers is used
for each of its entries (``world.process_std=0.001`` means ``[0.001, 0.001, 0.001]``).

Seeds: run ``i`` of a point uses

- ``common`` (the default): ``seed + i``, the project's scheme (deploy.reproduce, deploy.launch):
  every point sees the same noise draws, so differences between points are the parameters', not
  the noise's (common random numbers), and a point equal to the base scenario gives its numbers;
- ``independent``: ``SeedSequence([seed, hash(point), i])``, a different stream per point.

Either way a run's seed is a function of (base seed, grid point, run index) alone, never of the
order the runs execute in, so a sweep gives the same numbers serial, on local cores or a cluster.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import itertools
import json
import math
import tomllib
import typing
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.scenario import Scenario, ScenarioError, from_dict, to_dict

__all__ = ["Axis", "DERIVED", "SEED_SCHEMES", "scenario_keys", "parse_set", "parse_grid_file", "check_axes",
           "points", "apply_point", "run_seed", "point_label", "run_once", "flatten_metrics", "summarise"]

DERIVED = {
    "landmarks.count": "keep the first N landmarks (by id) of the base scenario",
    "robots.n": "N robots (leader included, 2..249) in formation robots.formation, made from the base scenario "
                "(its leader, filters and gains; deploy.scenario_gen)",
    "robots.formation": "echelon|chain|vee|tree: the formation robots.n makes (default echelon)",
}
SEED_SCHEMES = ("common", "independent")
# Keys a grid may not set: the seed is each run's (--seed, --seeds); the name is the point's label.
_RESERVED = {"seed": "each run's seed comes from --seed and --seeds, not from the grid"}


@dataclass(frozen=True)
class Axis:
    key: str
    values: tuple[Any, ...]


def _leaf_types(cls: type = Scenario, prefix: str = "") -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        if dataclasses.is_dataclass(t):
            out.update(_leaf_types(t, f"{prefix}{f.name}."))
        else:
            out[f"{prefix}{f.name}"] = t
    return out


def scenario_keys() -> list[str]:
    """Every key a grid may set: the scenario's leaves and the derived keys, sorted."""
    keys = set(_leaf_types()) - set(_RESERVED)
    return sorted(keys | set(DERIVED))


def _unknown_key(key: str) -> ScenarioError:
    keys = scenario_keys()
    near = difflib.get_close_matches(key, keys, n=3, cutoff=0.5)
    hint = f"; did you mean {' or '.join(near)}?" if near else ""
    return ScenarioError(f"unknown scenario key {key!r}{hint} (valid keys: {', '.join(keys)})")


def _check_key(key: str) -> None:
    if key in _RESERVED:
        raise ScenarioError(f"{key!r} cannot be swept: {_RESERVED[key]}")
    if key not in DERIVED and key not in _leaf_types():
        raise _unknown_key(key)


def _split_top(text: str) -> list[str]:
    """Split at commas outside brackets, braces and quotes: '[1,2],[3,4]' -> ['[1,2]', '[3,4]']."""
    parts, depth, quote, cur = [], 0, "", []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts]


def _parse_value(text: str) -> Any:
    """A TOML value (1, 0.5, true, [0.1, 0.2], {id = 1, x_m = 2.0, y_m = 0.0}, "hold"), or the bare
    text as a string (hold, tree)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_set(arg: str) -> Axis:
    """``KEY=V1,V2,...`` (a --set option) -> Axis; a bad key or an empty value raises ScenarioError."""
    key, sep, rest = arg.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError(f"--set {arg!r}: expected KEY=VALUE[,VALUE...], e.g. control.k1=0.5,0.85")
    _check_key(key)
    texts = _split_top(rest)
    if any(t == "" for t in texts):
        raise ScenarioError(f"--set {arg!r}: an empty value (expected KEY=VALUE[,VALUE...])")
    return Axis(key, tuple(_parse_value(t) for t in texts))


def _flatten(table: dict, prefix: str, source: str) -> list[Axis]:
    out = []
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out += _flatten(v, f"{key}.", source)
        elif isinstance(v, list) and v:
            _check_key(key)
            out.append(Axis(key, tuple(v)))
        else:
            raise ScenarioError(f"{source}: grid.{key} must be a non-empty list of the values to try, got {v!r}")
    return out


GRID_FILE_KEYS = ("scenario", "runs", "seed", "seeds", "duration_s", "grid")


def parse_grid_file(text: str, source: str) -> tuple[list[Axis], dict[str, Any]]:
    """A TOML grid file -> (axes, options). Options (all optional): scenario, runs, seed, seeds,
    duration_s; the axes are the [grid] table, nested tables giving dotted keys."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{source}: not valid TOML: {e}") from None
    unknown = sorted(set(data) - set(GRID_FILE_KEYS))
    if unknown:
        raise ScenarioError(f"{source}: unknown key {unknown[0]} (a grid file has {', '.join(GRID_FILE_KEYS)})")
    grid = data.pop("grid", {})
    if not isinstance(grid, dict):
        raise ScenarioError(f"{source}: grid must be a table ([grid])")
    return _flatten(grid, "", source), data


def check_axes(axes: list[Axis]) -> None:
    """Refuse a key given twice, and robots.formation without robots.n."""
    seen: set[str] = set()
    for a in axes:
        if a.key in seen:
            raise ScenarioError(f"scenario key {a.key} is swept twice (give all its values in one --set or grid entry)")
        seen.add(a.key)
    if "robots.formation" in seen and "robots.n" not in seen:
        raise ScenarioError("robots.formation needs robots.n (the number of robots to place)")
    if "robots" in seen and "robots.n" in seen:
        raise ScenarioError("robots and robots.n both set the robots: sweep one of them")


def points(axes: list[Axis]) -> list[dict[str, Any]]:
    """Every combination of the axes' values, first axis slowest; one empty point for no axes."""
    return [dict(zip((a.key for a in axes), combo)) for combo in itertools.product(*(a.values for a in axes))]


def _broadcast(tp: Any, value: Any) -> Any:
    """A scalar for a fixed-length tuple of one scalar type -> that many copies of it."""
    if typing.get_origin(tp) is tuple and not isinstance(value, (list, dict)):
        args = typing.get_args(tp)
        if args and Ellipsis not in args and len(set(args)) == 1 and args[0] in (float, int):
            return [value] * len(args)
    return value


def apply_point(base: Scenario, point: dict[str, Any]) -> Scenario:
    """``base`` with the point's values, validated like a loaded file; a bad value raises a one-line
    ScenarioError naming the key and the value."""
    leaves = _leaf_types()
    d = to_dict(base)
    for key, value in point.items():
        if key in DERIVED:
            continue
        _check_key(key)
        node = d
        *path, last = key.split(".")
        for part in path:
            node = node[part]
        node[last] = _broadcast(leaves[key], value)
    try:
        sc = from_dict(d)
    except ScenarioError as e:
        raise ScenarioError(f"{_label_values(point)}: {e}") from None
    if "landmarks.count" in point:
        n = point["landmarks.count"]
        lms = tuple(sorted(sc.landmarks, key=lambda l: l.id))
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= len(lms):
            raise ScenarioError(f"landmarks.count = {n!r}: must be an integer in 0..{len(lms)} "
                                f"(the base scenario has {len(lms)} landmarks)")
        sc = sc.replace(landmarks=lms[:n])
    if "robots.n" in point:
        from deploy.scenario_gen import FORMATIONS, make

        n, kind = point["robots.n"], point.get("robots.formation", "echelon")
        if kind not in FORMATIONS:
            raise ScenarioError(f"robots.formation = {kind!r}: must be one of {', '.join(FORMATIONS)}")
        if isinstance(n, bool) or not isinstance(n, int):
            raise ScenarioError(f"robots.n = {n!r}: must be an integer (2..249)")
        try:
            sc = make(sc, kind, n, name=sc.name)
        except ValueError as e:
            raise ScenarioError(f"robots.n = {n!r}: {e}") from None
    return sc


def run_seed(base_seed: int, point: dict[str, Any], run: int, scheme: str = "common") -> int:
    """The seed of run ``run`` of ``point``: from (base seed, point, run) alone (module docstring)."""
    if scheme == "common":
        return base_seed + run
    if scheme != "independent":
        raise ScenarioError(f"--seeds must be one of {', '.join(SEED_SCHEMES)}, got {scheme!r}")
    digest = hashlib.sha256(json.dumps(point, sort_keys=True).encode()).digest()
    h = int.from_bytes(digest[:8], "little")
    # 63 bits: the seed is written into TOML (signed 64-bit integers) when a run is launched
    return int(np.random.SeedSequence([base_seed, h, run]).generate_state(1, np.uint64)[0]) >> 1


def _fmt(v: Any) -> str:
    return json.dumps(v, separators=(",", ":")) if isinstance(v, (list, dict)) else str(v)


def _label_values(point: dict[str, Any]) -> str:
    return ", ".join(f"{k}={_fmt(v)}" for k, v in point.items()) or "the base scenario"


def point_label(point: dict[str, Any]) -> str:
    """``control.k1=0.5, sensors.bearing_std_rad=0.01`` (for tables and legends)."""
    return _label_values(point)


def flatten_metrics(m: dict[str, Any], prefix: str = "") -> dict[str, float]:
    """run_metrics' numeric leaves as ``section.name`` -> float (per-follower tables and labels left
    out; the strings 'inf'/'nan' it writes for JSON read back as floats)."""
    out: dict[str, float] = {}
    for k, v in m.items():
        if k in ("followers", "t_converged_s", "seed", "steps", "dt_s", "n_landmarks", "scenario"):
            continue
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten_metrics(v, f"{key}."))
        elif isinstance(v, bool):
            continue
        elif isinstance(v, (int, float)):
            out[key] = float(v)
        elif isinstance(v, str) and v in ("inf", "-inf", "nan"):
            out[key] = float(v)
    return out


def run_once(scenario: Scenario) -> dict[str, float]:
    """One in-process lockstep run of ``scenario`` (its seed already the run's) -> flat metrics.
    A task for deploy.parallel.Runner."""
    from deploy.metrics import run_metrics
    from deploy.sim import run_in_process

    return flatten_metrics(run_metrics(run_in_process(scenario)))


def summarise(runs: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per metric over a point's runs: n, mean, median, sd (n - 1; NaN for one run), min, max."""
    names = sorted(set().union(*runs)) if runs else []
    out = {}
    for name in names:
        a = np.array([r.get(name, math.nan) for r in runs], dtype=float)
        with np.errstate(invalid="ignore"):
            out[name] = {
                "n": int(len(a)),
                "mean": float(np.mean(a)),
                "median": float(np.median(a)),
                "sd": float(np.std(a, ddof=1)) if len(a) > 1 else math.nan,
                "min": float(np.min(a)),
                "max": float(np.max(a)),
            }
    return out
