"""Campaign files: a base scenario and the quantities varied around it, expanded into runs.

A campaign is a TOML file (``examples/*.toml``; the format is documented in
README.md, "Robustness campaigns").  Every setting of a run has a dotted name
in one of these namespaces, used both for the base scenario (a TOML table of
that name) and for the varied quantities (``[[vary]]`` entries):

==================  ==========================================================
``fmus.plant``      plant FMU path (relative to the campaign file)
``fmus.controller`` controller FMU path
``run.NAME``        RunConfig field: dt, t_end, plant_interface, rtol, s_h_hold,
                    coupling; and ``run.timeout_s`` (wall-clock limit per run)
``plant.NAME``      plant FMU parameter or start state (theta, psi0, ...): what
                    the robot really is
``controller.NAME`` controller FMU parameter: its settings and the model it
                    believes (``controller.m0`` = 0.16 with ``plant.m0`` = 0.18
                    is a model mismatch)
``robot.NAME``      a robot or gait parameter given to both FMUs (no mismatch)
``noise.CHANNEL``   standard deviation of the Gaussian noise added to the
                    measured theta, psi0, dtheta or dpsi0 (rad, rad/s)
``measurement.delay_steps``  the controller sees the state of that many steps ago
``debug.fault``     test hook: "raise", "crash" (kills the worker), "hang" (between
                    steps), "hang-hard" (inside a step, as in an FMU's C code)
==================  ==========================================================

Varied quantities are either grids (``values = [...]``; several names varied
together with ``names = [...]`` and a list of tuples) whose Cartesian product
is taken, or random (``uniform``, ``loguniform``, ``normal``, ``choice``),
drawn ``samples`` times per grid point.  Draw ``i`` is the same at every grid
point (common random numbers: NSLQC and NMPC meet the same perturbed robots
and the same noise), and reproducible from ``[campaign] seed``.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

NAMESPACES = ("fmus", "run", "plant", "controller", "robot", "noise", "measurement", "debug")
RUN_FIELDS = {"dt": float, "t_end": float, "plant_interface": str, "rtol": float, "s_h_hold": str,
              "coupling": str, "timeout_s": float}
CHANNELS = ("theta", "psi0", "dtheta", "dpsi0")
DISTRIBUTIONS = ("uniform", "loguniform", "normal", "choice")
FAULTS = ("", "raise", "crash", "hang", "hang-hard")
MODE_NAMES = {0: "NSLQC", 1: "NMPC"}
CRITERIA = {"max_abs_theta": "max |theta| over the run, rad (at most)",
            "min_head_z": "head_z over the run, m (at least)",
            "no_fallback": "no NMPC step rejected in favour of the NSLQC law"}
DEFAULTS = {"run.dt": 0.01, "run.t_end": 10.0, "run.timeout_s": 600.0, "measurement.delay_steps": 0,
            "fmus.plant": "build/SnakePassiveJoint.fmu", "fmus.controller": "build/RollingControllerNative.fmu",
            "debug.fault": ""}


class CampaignError(ValueError):
    """A campaign file that cannot be run (one line: where and what)."""


@dataclass
class Quantity:
    """One [[vary]] entry: a grid over one or more names, or a random distribution."""

    names: tuple[str, ...]
    values: list | None = None          # grid: one tuple per point
    distribution: str | None = None     # random: one of DISTRIBUTIONS
    arguments: list | None = None

    @property
    def is_grid(self) -> bool:
        return self.values is not None


@dataclass
class Campaign:
    name: str
    path: Path
    seed: int
    samples: int
    base: dict[str, object]
    quantities: list[Quantity]
    criteria: dict[str, object]
    text_hash: str = ""
    runs: list[dict] = field(default_factory=list)

    @property
    def varied(self) -> list[str]:
        """The varied names, in file order (a column each in the results)."""
        return [n for q in self.quantities for n in q.names]


def _flatten(table: dict, where: str) -> dict[str, object]:
    """{"plant": {"m0": 0.18}} -> {"plant.m0": 0.18}."""
    flat = {}
    for namespace, entries in table.items():
        if namespace not in NAMESPACES:
            continue
        if not isinstance(entries, dict):
            raise CampaignError(f"{where}: [{namespace}] must be a table of NAME = VALUE")
        for name, value in entries.items():
            if namespace == "noise" and isinstance(value, dict):
                raise CampaignError(f"{where}: noise.{name} must be a number")
            flat[f"{namespace}.{name}"] = value
    return flat


def _check_name(name: str, where: str) -> None:
    namespace, _, rest = name.partition(".")
    if namespace not in NAMESPACES or not rest:
        raise CampaignError(f"{where}: {name!r} is not NAMESPACE.NAME with a namespace of "
                            f"{', '.join(NAMESPACES)}")
    if namespace == "run" and rest not in RUN_FIELDS:
        raise CampaignError(f"{where}: run.{rest} is not one of {', '.join('run.' + f for f in RUN_FIELDS)}")
    if namespace == "noise" and rest not in CHANNELS:
        raise CampaignError(f"{where}: noise.{rest}: the channels are {', '.join(CHANNELS)}")
    if namespace == "measurement" and rest != "delay_steps":
        raise CampaignError(f"{where}: measurement.{rest}: only measurement.delay_steps exists")
    if namespace == "fmus" and rest not in ("plant", "controller"):
        raise CampaignError(f"{where}: fmus.{rest}: only fmus.plant and fmus.controller exist")
    if namespace == "debug" and rest != "fault":
        raise CampaignError(f"{where}: debug.{rest}: only debug.fault exists")


def _check_value(name: str, value, where: str) -> None:
    namespace, _, rest = name.partition(".")
    if namespace in ("fmus", "debug") or (namespace == "run" and RUN_FIELDS[rest] is str):
        if not isinstance(value, str):
            raise CampaignError(f"{where}: {name} must be a string, got {value!r}")
        if namespace == "debug" and value not in FAULTS:
            raise CampaignError(f"{where}: debug.fault must be one of {FAULTS}, got {value!r}")
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CampaignError(f"{where}: {name} must be a finite number, got {value!r}")
    if namespace == "noise" and value < 0:
        raise CampaignError(f"{where}: {name} is a standard deviation, must be >= 0, got {value!r}")
    if name == "measurement.delay_steps" and (value < 0 or value != int(value)):
        raise CampaignError(f"{where}: measurement.delay_steps must be a whole number >= 0, got {value!r}")
    if name == "run.timeout_s" and value <= 0:
        raise CampaignError(f"{where}: run.timeout_s must be positive, got {value!r}")


def _parse_quantity(entry: dict, i: int) -> Quantity:
    where = f"[[vary]] #{i + 1}"
    if not isinstance(entry, dict):
        raise CampaignError(f"{where}: must be a table")
    if ("name" in entry) == ("names" in entry):
        raise CampaignError(f"{where}: give exactly one of name = \"NS.NAME\" or names = [...]")
    names = (entry["name"],) if "name" in entry else tuple(entry["names"])
    if not names or not all(isinstance(n, str) for n in names):
        raise CampaignError(f"{where}: names must be strings")
    for name in names:
        _check_name(name, where)
    kinds = [k for k in ("values", *DISTRIBUTIONS) if k in entry]
    unknown = set(entry) - {"name", "names", "values", *DISTRIBUTIONS}
    if unknown:
        raise CampaignError(f"{where} ({names[0]}): unknown key {', '.join(sorted(unknown))}")
    if len(kinds) != 1:
        raise CampaignError(f"{where} ({names[0]}): give exactly one of values = [...] (a grid) or a "
                            f"distribution ({', '.join(DISTRIBUTIONS)})")
    kind = kinds[0]
    if kind == "values":
        values = entry["values"]
        if not isinstance(values, list) or not values:
            raise CampaignError(f"{where} ({names[0]}): values must be a non-empty list")
        points = []
        for value in values:
            point = tuple(value) if len(names) > 1 else (value,)
            if len(point) != len(names):
                raise CampaignError(f"{where}: each value must list {len(names)} items ({', '.join(names)})")
            for name, v in zip(names, point):
                _check_value(name, v, where)
            points.append(point)
        return Quantity(names, values=points)
    if len(names) != 1:
        raise CampaignError(f"{where}: a random quantity has one name")
    args = entry[kind]
    if not isinstance(args, list) or not args:
        raise CampaignError(f"{where} ({names[0]}): {kind} takes a list")
    if kind == "choice":
        for v in args:
            _check_value(names[0], v, where)
    else:
        if len(args) != 2 or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args):
            raise CampaignError(f"{where} ({names[0]}): {kind} = [a, b] with two numbers")
        a, b = args
        if kind in ("uniform", "loguniform") and not a < b:
            raise CampaignError(f"{where} ({names[0]}): {kind} needs low < high, got {args}")
        if kind == "loguniform" and a <= 0:
            raise CampaignError(f"{where} ({names[0]}): loguniform needs low > 0, got {args}")
        if kind == "normal" and b < 0:
            raise CampaignError(f"{where} ({names[0]}): normal = [mean, std] needs std >= 0, got {args}")
    return Quantity(names, distribution=kind, arguments=list(args))


def load_campaign(path) -> Campaign:
    """Read and check a campaign file, and expand it into its runs (``campaign.runs``)."""
    path = Path(path)
    if not path.is_file():
        raise CampaignError(f"campaign file not found: {path}")
    raw = path.read_bytes()
    try:
        doc = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise CampaignError(f"campaign {path}: not valid TOML: {exc}") from None
    where = f"campaign {path.name}"
    head = doc.get("campaign", {})
    unknown = set(doc) - {"campaign", "criteria", "vary", *NAMESPACES}
    if unknown:
        raise CampaignError(f"{where}: unknown table {', '.join(sorted(unknown))}")
    seed, samples = head.get("seed", 0), head.get("samples", 1)
    for key, value in (("seed", seed), ("samples", samples)):
        if isinstance(value, bool) or not isinstance(value, int) or value < (0 if key == "seed" else 1):
            raise CampaignError(f"{where}: [campaign] {key} must be a whole number"
                                f"{' >= 0' if key == 'seed' else ' >= 1'}, got {value!r}")
    base = dict(DEFAULTS)
    flat = _flatten(doc, where)
    for name, value in flat.items():
        _check_name(name, where)
        _check_value(name, value, where)
    base.update(flat)
    quantities = [_parse_quantity(e, i) for i, e in enumerate(doc.get("vary", []))]
    names = [n for q in quantities for n in q.names]
    dupes = {n for n in names if names.count(n) > 1}
    if dupes:
        raise CampaignError(f"{where}: varied twice: {', '.join(sorted(dupes))}")
    criteria = doc.get("criteria", {})
    bad = set(criteria) - set(CRITERIA)
    if bad:
        raise CampaignError(f"{where}: unknown criterion {', '.join(sorted(bad))} (known: {', '.join(CRITERIA)})")
    if "no_fallback" in criteria and not isinstance(criteria["no_fallback"], bool):
        raise CampaignError(f"{where}: criteria.no_fallback must be true or false")
    for key in ("max_abs_theta", "min_head_z"):
        if key in criteria and (isinstance(criteria[key], bool) or not isinstance(criteria[key], (int, float))):
            raise CampaignError(f"{where}: criteria.{key} must be a number")
    has_random = any(not q.is_grid for q in quantities)
    campaign = Campaign(name=str(head.get("name", path.stem)), path=path, seed=seed,
                        samples=samples if has_random else 1, base=base, quantities=quantities,
                        criteria=dict(criteria), text_hash=hashlib.sha1(raw).hexdigest()[:12])
    campaign.runs = expand(campaign)
    return campaign


def _draw(q: Quantity, rng: np.random.Generator):
    a = q.arguments
    if q.distribution == "uniform":
        return float(rng.uniform(a[0], a[1]))
    if q.distribution == "loguniform":
        return float(math.exp(rng.uniform(math.log(a[0]), math.log(a[1]))))
    if q.distribution == "normal":
        return float(rng.normal(a[0], a[1]))
    value = a[int(rng.integers(len(a)))]
    return value


def controller_label(settings: dict, fmu_varied: bool = False) -> str:
    """'NMPC' or 'NSLQC'; with the controller FMU's folder and name first when the campaign varies the FMU."""
    mode = settings.get("controller.mode")
    law = MODE_NAMES.get(int(mode), f"mode {mode}") if mode is not None else "default law"
    if not fmu_varied:
        return law
    path = Path(str(settings["fmus.controller"]))
    return f"{path.parent.name}/{path.stem} {law}"  # e.g. "k4/RollingController NMPC"


def run_key(settings: dict) -> str:
    """Content hash of a run's settings: the same run has the same key in every expansion (--resume)."""
    text = json.dumps(settings, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def expand(campaign: Campaign) -> list[dict]:
    """Every run: the base settings overridden by one grid point and one random draw."""
    grids = [q for q in campaign.quantities if q.is_grid]
    randoms = [q for q in campaign.quantities if not q.is_grid]
    folder = campaign.path.parent
    runs = []
    for point in itertools.product(*[q.values for q in grids]):
        for sample in range(campaign.samples):
            # One stream per draw index, independent of the grid point.
            seq = np.random.SeedSequence([campaign.seed, sample])
            draw_seed, noise_seed = seq.spawn(2)
            rng = np.random.default_rng(draw_seed)
            settings = dict(campaign.base)
            varied = {}
            for q, values in zip(grids, point):
                varied.update(zip(q.names, values))
            for q in randoms:  # drawn in file order, every time, so draws do not shift
                varied[q.names[0]] = _draw(q, rng)
            settings.update(varied)
            for role in ("plant", "controller"):
                fmu = Path(str(settings[f"fmus.{role}"]))
                settings[f"fmus.{role}"] = str(fmu if fmu.is_absolute() else (folder / fmu).resolve()
                                               if (folder / fmu).exists() else fmu.resolve())
            settings["measurement.noise_seed"] = int(noise_seed.generate_state(1)[0])
            runs.append({"index": len(runs), "sample": sample, "key": run_key(settings),
                         "controller": controller_label(settings, "fmus.controller" in campaign.varied), "settings": settings,
                         "varied": varied})
    return runs


def run_config_parts(settings: dict) -> dict:
    """Split a run's flat settings into what harness.master.cosim needs (see harness/sweep/runner.py)."""
    parts = {"plant": {}, "controller": {}, "robot": {}, "run": {}, "noise": dict.fromkeys(CHANNELS, 0.0)}
    for name, value in settings.items():
        namespace, _, rest = name.partition(".")
        if namespace in parts:
            parts[namespace][rest] = value
    return parts
