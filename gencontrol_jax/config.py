"""TOML design configs: parse, validate (naming the key and the allowed range), build.

A config has the tables ``[plant]``, ``[scenario]``, ``[uncertainty]``, ``[spec]``,
``[weights]``, ``[objective]``, ``[design]``, ``[llm]`` and the optional
``[implementation]`` (ADC, sensor noise and filter, PWM resolution: the design is tuned
and judged with them on, see :func:`implementation_table`); every key has a default
(the paper case, ``gencontrol_jax/configs/paper_case.toml``). Unknown tables or keys,
wrong types and out-of-range values raise :class:`ConfigError` with one line such as
``plant.capacitance must be > 0 F, got -0.0011``.
"""

import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path

from .metrics import Band
from .objective import Objective, Spec, Weights
from .plants import PLANTS, TransferFunctionPlant
from .plants.tf import auto_input_limits
from .scenario import Scenario, uncertainty_batch
from .tracking import scale_free_weights, tracking_scenario

PAPER_CASE = Path(__file__).parent / "configs" / "paper_case.toml"


class ConfigError(ValueError):
    pass


def _num(v):
    return isinstance(v, int | float) and not isinstance(v, bool)


SCENARIO_KEYS = {"t_end": "s", "control_period": "s", "reference": "", "initial_state": ""}
UNCERTAINTY_KEYS = {"mode", "n_draws", "seed"}


def _field_kinds(fields_: dict, skip: frozenset = frozenset()) -> dict:
    """``{name: python type}`` of the scalar/str/bool/tuple-of-str settings of a class
    (its annotations, ``X | None`` as ``X``): the config accepts exactly these keys."""
    import enum
    import types
    import typing

    out = {}
    for name, hint in fields_.items():
        if name in skip:
            continue
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
            hint = args[0] if len(args) == 1 else hint
        if typing.get_origin(hint) is tuple:
            out[name] = list
        elif hint in (int, float, str, bool):
            out[name] = hint
        elif isinstance(hint, type) and issubclass(hint, enum.StrEnum):
            out[name] = str  # an enum setting is written as its value
    return out


def _design_keys() -> dict:
    import typing

    from .search.settings import DesignSettings

    return _field_kinds(typing.get_type_hints(DesignSettings))


def _llm_keys() -> dict:
    import inspect

    from .search.llm import LLMPolicy

    params = inspect.signature(LLMPolicy.__init__).parameters
    hints = {n: p.annotation for n, p in params.items() if n not in ("self", "model")}
    kinds = _field_kinds(hints, skip=frozenset({"api_key", "cache_dir"}))
    return {"model": str, **kinds}


TABLES = {
    "plant",
    "scenario",
    "uncertainty",
    "spec",
    "weights",
    "objective",
    "design",
    "llm",
    "implementation",
}
IMPLEMENTATION_KEYS = {"pwm_bits", "seed", "sensors"}
SENSOR_KEYS = {"bits", "full_scale", "noise_rms", "filter_tau"}


@dataclass(frozen=True)
class DesignConfig:
    plant: object
    scenario: Scenario
    batch: tuple | None
    objective: Objective
    design: dict
    llm: dict
    raw: dict
    implementation: object = None  # an Implementation, or None: the ideal loop


def load_config(path: Path | str | None = None) -> DesignConfig:
    path = Path(path) if path is not None else PAPER_CASE
    if path.is_dir():
        raise ConfigError(f"config path {path} is a directory; give a .toml file")
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path} not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"config file {path} cannot be read: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    return build_config(raw)


def _check_type(where: str, value, kind) -> None:
    ok = (
        _num(value)
        if kind is float
        else isinstance(value, kind) and not (kind is int and isinstance(value, bool))
    )
    if not ok:
        raise ConfigError(
            f"{where} must be {'a number' if kind is float else kind.__name__}, got {value!r}"
        )


def build_config(raw: dict) -> DesignConfig:
    unknown = set(raw) - TABLES
    if unknown:
        raise ConfigError(f"unknown table [{sorted(unknown)[0]}]; allowed: {sorted(TABLES)}")
    p = dict(raw.get("plant", {}))
    kind = p.pop("type", "boost")
    if kind not in PLANTS:
        raise ConfigError(f"plant.type must be one of {sorted(PLANTS)}, got {kind!r}")
    reference = raw.get("scenario", {}).get("reference", 1.0)
    plant = _build_plant(kind, p, reference if _num(reference) else 1.0)
    case = type(plant).default_case
    tracking = isinstance(plant, TransferFunctionPlant)

    s = dict(raw.get("scenario", {}))
    exo_names = tuple(plant.exogenous_names)  # in the plant's order (a set varied per process)
    for k in s:
        if k not in SCENARIO_KEYS and k not in exo_names:
            raise ConfigError(
                f"unknown key scenario.{k}; allowed: {sorted(set(SCENARIO_KEYS) | set(exo_names))}"
            )
    spec_early = raw.get("spec", {})
    try:
        if tracking:
            settling = spec_early.get("settling_time")
            scenario = tracking_scenario(
                plant,
                settling_time=settling if _num(settling) else None,
                t_end=s.get("t_end"),
                control_period=s.get("control_period"),
                reference=float(s.get("reference", 1.0)),
                disturbance=_schedule(s.get("input_disturbance", 0.0)),
            )
        else:
            defaults = case.scenario
            if "control_period" in defaults:
                period = s.get("control_period", defaults["control_period"])
            else:  # a converter: one control period per switching period
                period = s.get("control_period", 1.0 / float(plant.switching_frequency))
            _check_signals(plant, {n: s.get(n, defaults.get(n, 0.0)) for n in exo_names})
            scenario = Scenario.build(
                t_end=float(s.get("t_end", defaults["t_end"])),
                control_period=float(period),
                reference=_schedule(s.get("reference", defaults["reference"])),
                exogenous={n: _schedule(s.get(n, defaults.get(n, 0.0))) for n in exo_names},
                initial_state=s.get("initial_state"),
            )
        scenario.check(plant)
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(_as_key(str(e), "scenario")) from None

    u = dict(raw.get("uncertainty", {}))
    rel = {k: v for k, v in u.items() if k not in UNCERTAINTY_KEYS}
    for k, v in rel.items():
        if isinstance(v, list):
            if len(v) != 2 or not all(map(_num, v)) or not v[0] < v[1]:
                raise ConfigError(
                    f"uncertainty.{k} must be a relative half-range (0.2) or an absolute "
                    f"range [low, high] with low < high, got {v!r}"
                )
            continue
        _check_type(f"uncertainty.{k}", v, float)
        if not 0 <= v < 1:
            raise ConfigError(f"uncertainty.{k} must be a relative half-range in [0, 1), got {v}")
    batch = None
    if rel:
        import jax

        try:
            batch = uncertainty_batch(
                plant,
                scenario,
                rel,
                mode=u.get("mode", "corners"),
                n_draws=int(u.get("n_draws", 16)),
                key=jax.random.key(int(u.get("seed", 0))),
            )
        except ValueError as e:
            raise ConfigError(_as_key(str(e), "uncertainty")) from None

    spec_raw = _spec_table(dict(raw.get("spec", {})), plant)
    w_raw = dict(raw.get("weights", {}))
    w_fields = {f.name for f in fields(Weights)}
    for k, v in w_raw.items():
        if k not in w_fields:
            raise ConfigError(f"unknown key weights.{k}; allowed: {sorted(w_fields)}")
        _check_type(f"weights.{k}", v, float)
        if v < 0:
            raise ConfigError(f"weights.{k} must be >= 0, got {v}")
    o_raw = dict(raw.get("objective", {}))
    if set(o_raw) - {"aggregate"}:
        raise ConfigError(f"unknown key objective.{sorted(set(o_raw) - {'aggregate'})[0]}")
    agg = o_raw.get("aggregate", "mean")
    if agg not in ("mean", "worst"):
        raise ConfigError(f"objective.aggregate must be 'mean' or 'worst', got {agg!r}")
    try:
        spec = Spec(**spec_raw)
    except ValueError as e:
        raise ConfigError("spec." + str(e).removeprefix("Spec: ")) from None
    try:
        if "input_per_output" in plant.design_values():  # TF plants, motors: scale-free
            floor = 0.0 if tracking else 0.05  # a drive's no-load input is near zero
            weights = scale_free_weights(plant, scenario, input_floor=floor, **w_raw)
        else:
            weights = Weights(**w_raw)
    except ValueError as e:
        raise ConfigError(_as_key(str(e), "weights")) from None
    objective = Objective(spec=spec, weights=weights, aggregate=agg)

    design = dict(raw.get("design", {}))
    design_keys = _design_keys()
    for k, v in design.items():
        if k not in design_keys:
            raise ConfigError(f"unknown key design.{k}; allowed: {sorted(design_keys)}")
        _check_type(f"design.{k}", v, design_keys[k])
        if design_keys[k] is list:
            if not all(isinstance(x, str) for x in v):
                raise ConfigError(f"design.{k} must be a list of strings, got {v!r}")
            design[k] = tuple(v)
    try:
        from .search.settings import DesignSettings

        DesignSettings(**design)  # every range check lives in the class
    except (ValueError, TypeError) as e:
        raise ConfigError("design." + str(e).removeprefix("DesignSettings: ")) from None
    llm = dict(raw.get("llm", {}))
    llm_keys = _llm_keys()
    for k, v in llm.items():
        if k not in llm_keys:
            raise ConfigError(f"unknown key llm.{k}; allowed: {sorted(llm_keys)}")
        _check_type(f"llm.{k}", v, llm_keys[k])
    implementation = None
    if "implementation" in raw:
        implementation = implementation_table(raw["implementation"], plant)
    return DesignConfig(plant, scenario, batch, objective, design, llm, raw, implementation)


def implementation_table(table, plant):
    """``[implementation]`` as an :class:`~gencontrol_jax.implementation.Implementation`::

        [implementation]
        pwm_bits = 10                  # PWM counter resolution over the input bounds
        seed = 0                       # the sensor-noise seed
        [implementation.sensors.v_out] # one table per measurement of the plant
        bits = 12                      # ADC resolution (needs full_scale)
        full_scale = [0.0, 150.0]      # ADC input range, the measurement's unit
        noise_rms = "0.2 %"            # RMS white noise: % of the full-scale span, or
                                       # a number in the measurement's unit
        filter_tau = 20e-6             # s, first-order sensor filter (optional)

    Errors name the key; a sensor the plant does not measure lists its measurements.
    """
    from .implementation import Implementation, Sensor, measurement_names

    if not isinstance(table, dict):
        raise ConfigError(f"implementation must be a table, got {table!r}")
    for k in table:
        if k not in IMPLEMENTATION_KEYS:
            raise ConfigError(
                f"unknown key implementation.{k}; allowed: {sorted(IMPLEMENTATION_KEYS)}"
            )
    pwm_bits = table.get("pwm_bits")
    if pwm_bits is not None:
        _check_type("implementation.pwm_bits", pwm_bits, int)
        if not 1 <= pwm_bits <= 32:
            raise ConfigError(f"implementation.pwm_bits must be in [1, 32], got {pwm_bits}")
        lo, hi = (float(b) for b in plant.input_bounds())
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ConfigError(
                f"implementation.pwm_bits needs finite input bounds; the plant's are "
                f"[{lo:g}, {hi:g}] (set plant.input_limits)"
            )
    seed = table.get("seed", 0)
    _check_type("implementation.seed", seed, int)
    sensors_raw = table.get("sensors", {})
    if not isinstance(sensors_raw, dict):
        raise ConfigError(
            "implementation.sensors must be a table of measurement tables, e.g. "
            f"[implementation.sensors.v_out]; got {sensors_raw!r}"
        )
    names = measurement_names(plant)
    sensors = {}
    for name, t in sensors_raw.items():
        where = f"implementation.sensors.{name}"
        if name not in names:
            raise ConfigError(
                f"{where}: the plant ({type(plant).__name__}) has no measurement {name!r}; "
                f"its measurements are {list(names)}"
            )
        if not isinstance(t, dict):
            raise ConfigError(f"{where} must be a table with keys {sorted(SENSOR_KEYS)}")
        for k in t:
            if k not in SENSOR_KEYS:
                raise ConfigError(f"unknown key {where}.{k}; allowed: {sorted(SENSOR_KEYS)}")
        bits = t.get("bits")
        if bits is not None:
            _check_type(f"{where}.bits", bits, int)
            if not 1 <= bits <= 32:
                raise ConfigError(f"{where}.bits must be in [1, 32], got {bits}")
        full_scale = t.get("full_scale")
        if full_scale is not None:
            if not (
                isinstance(full_scale, list)
                and len(full_scale) == 2
                and all(map(_num, full_scale))
                and full_scale[0] < full_scale[1]
            ):
                raise ConfigError(
                    f"{where}.full_scale must be [lo, hi] with lo < hi, got {full_scale!r}"
                )
            full_scale = (float(full_scale[0]), float(full_scale[1]))
        if bits is not None and full_scale is None:
            raise ConfigError(f"{where}.full_scale is required with {where}.bits")
        noise = t.get("noise_rms")
        if isinstance(noise, str):
            text = noise.strip()
            try:
                if not text.endswith("%"):
                    raise ValueError
                pct = float(text[:-1])
            except ValueError:
                raise ConfigError(
                    f"{where}.noise_rms must be a number (the measurement's unit) or a "
                    f'percentage of the full-scale span such as "0.2 %", got {noise!r}'
                ) from None
            if full_scale is None:
                raise ConfigError(
                    f"{where}.noise_rms as a percentage needs {where}.full_scale "
                    "(it is a percentage of the full-scale span)"
                )
            noise = pct / 100.0 * (full_scale[1] - full_scale[0])
        elif noise is not None:
            _check_type(f"{where}.noise_rms", noise, float)
        if noise is not None and not (math.isfinite(noise) and noise >= 0):
            raise ConfigError(f"{where}.noise_rms must be >= 0, got {noise!r}")
        tau = t.get("filter_tau")
        if tau is not None:
            _check_type(f"{where}.filter_tau", tau, float)
            if not (math.isfinite(tau) and tau > 0):
                raise ConfigError(f"{where}.filter_tau must be > 0 s, got {tau!r}")
        sensors[name] = Sensor(
            bits=bits,
            full_scale=full_scale,
            noise_rms=None if noise is None else float(noise),
            filter_tau=None if tau is None else float(tau),
        )
    try:
        return Implementation.build(plant, sensors, pwm_bits=pwm_bits, seed=seed)
    except ValueError as e:
        raise ConfigError("implementation: " + str(e).removeprefix("Implementation: ")) from None


TF_KEYS = {"num": list, "den": list, "delay": float, "gain": float, "input_limits": list}


def _build_plant(kind: str, p: dict, reference: float = 1.0):
    """The plant of ``[plant]``: the class's default case with the table's keys over it
    (a partial table keeps the other defaults; a TF plant takes num and den together;
    its input limits, unless given, derived for the scenario's ``reference``)."""
    cls = PLANTS[kind]
    if cls is TransferFunctionPlant:
        if "num" not in p and "den" not in p:
            p = {**cls.default_case.parameters, **p}
        for k, v in p.items():
            if k not in TF_KEYS:
                raise ConfigError(f"unknown key plant.{k}; {kind} takes {sorted(TF_KEYS)}")
            if k == "input_limits" and v in ("none", "auto"):
                continue
            if TF_KEYS[k] is list:
                if not (isinstance(v, list) and v and all(_num(x) for x in v)):
                    raise ConfigError(f"plant.{k} must be a list of numbers, got {v!r}")
            else:
                _check_type(f"plant.{k}", v, float)
        for k in ("num", "den"):
            if k not in p:
                raise ConfigError(f"plant.{k} is required for plant.type = 'tf'")
        limits = p.get("input_limits", "auto")
        if limits not in ("none", "auto") and len(limits) != 2:
            raise ConfigError(
                f'plant.input_limits must be [low, high], "auto" or "none", got {limits!r}'
            )
        try:
            if limits == "auto":
                p = {
                    **p,
                    "input_limits": auto_input_limits(
                        p["num"], p["den"], p.get("gain", 1.0), reference
                    ),
                }
            return cls(**p)
        except ValueError as e:
            raise ConfigError("plant: " + str(e).partition(": ")[2]) from None
    allowed = {f.name for f in fields(cls)}
    for k, v in p.items():
        if k not in allowed:
            raise ConfigError(f"unknown key plant.{k}; {kind} takes {sorted(allowed)}")
        _check_type(f"plant.{k}", v, float)
    merged = {**cls.default_case.parameters, **p}
    try:
        return cls(**{k: float(v) for k, v in merged.items()})
    except TypeError as e:
        raise ConfigError(f"plant: {e}") from None
    except ValueError as e:
        raise ConfigError(_as_key(str(e), "plant")) from None


def _spec_table(spec_raw: dict, plant) -> dict:
    """Check ``[spec]``: each quantity a number, a table ``{limit, band, segments}`` or a
    list of tables; ``steady_window`` a fraction. Errors name the key."""
    spec_fields = {f.name for f in fields(Spec)}
    for k, v in spec_raw.items():
        if k not in spec_fields:
            raise ConfigError(f"unknown key spec.{k}; allowed: {sorted(spec_fields)}")
        if k == "steady_window":
            _check_type(f"spec.{k}", v, float)
            continue
        if k == "operations_per_step":
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(
                    f"spec.operations_per_step must be a whole number >= 1, got {v!r}"
                )
            continue
        items = v if isinstance(v, list) else [v]
        for i, item in enumerate(items):
            where = f"spec.{k}" + (f"[{i}]" if isinstance(v, list) else "")
            if isinstance(item, dict):
                extra = set(item) - {"limit", "band", "segments"}
                if extra or "limit" not in item:
                    raise ConfigError(
                        f"{where} takes keys limit, band, segments; got {sorted(item)}"
                    )
                value = item.get("limit")
                band = item.get("band")
                if isinstance(band, str) and plant.output_unit:
                    try:
                        Band.parse(band, plant.output_unit)
                    except ValueError as e:
                        raise ConfigError(
                            f"{where}.band: {str(e).removeprefix('Band: ')}"
                        ) from None
                where_value = f"{where}.limit"
            else:
                value, where_value = item, where
            _check_type(where_value, value, float)  # the range is the Spec's to check
    return spec_raw


def _check_signals(plant, signals: dict) -> None:
    """Every value of a resistance, power or voltage signal must be usable: a load
    resistance > 0 (a short circuit is not a load), an input voltage > 0."""
    positive = {"load_resistance": "ohm", "input_voltage": "V"}
    for name, v in signals.items():
        if name not in positive:
            continue
        values = [v] if _num(v) else [x[1] for x in v if isinstance(x, list) and len(x) == 2]
        bad = [x for x in values if _num(x) and not x > 0]
        if bad:
            raise ConfigError(
                f"scenario.{name} must be > 0 {positive[name]} at all times, got {bad[0]:g}"
            )


def _schedule(v):
    if _num(v):
        return float(v)
    if isinstance(v, list) and all(
        isinstance(x, list) and len(x) == 2 and all(map(_num, x)) for x in v
    ):
        return [(float(t), float(y)) for t, y in v]
    raise ConfigError(f"a schedule must be a number or [[t, value], ...], got {v!r}")


def _as_key(message: str, table: str) -> str:
    """Turn 'BoostAveraged: capacitance must be ...' into 'plant.capacitance must be ...'."""
    head, _, rest = message.partition(": ")
    first = rest.split(" ", 1)
    if rest and first[0].isidentifier() and len(first) > 1:
        return f"{table}.{first[0]} {first[1]}"
    return f"{table}: {rest or head}"
