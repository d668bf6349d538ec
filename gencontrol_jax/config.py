"""TOML design configs: parse, validate (naming the key and the allowed range), build.

A config has the tables ``[plant]``, ``[scenario]``, ``[uncertainty]``, ``[spec]``,
``[weights]``, ``[objective]``, ``[design]`` and ``[llm]``; every key has a default
(the paper case, ``gencontrol_jax/configs/paper_case.toml``). Unknown tables or keys,
wrong types and out-of-range values raise :class:`ConfigError` with one line such as
``plant.capacitance must be > 0 F, got -0.0011``.
"""

import tomllib
from dataclasses import dataclass, fields
from pathlib import Path

from .metrics import Band
from .objective import Objective, Spec, Weights
from .plants import PLANTS, TransferFunctionPlant
from .scenario import Scenario, uncertainty_batch
from .tracking import scale_free_weights, tracking_scenario

PAPER_CASE = Path(__file__).parent / "configs" / "paper_case.toml"


class ConfigError(ValueError):
    pass


def _num(v):
    return isinstance(v, int | float) and not isinstance(v, bool)


SCENARIO_KEYS = {"t_end": "s", "control_period": "s", "reference": "", "initial_state": ""}
UNCERTAINTY_KEYS = {"mode", "n_draws", "seed"}
DESIGN_KEYS = {
    "start": str,
    "population": int,
    "generations": int,
    "max_attempts": int,
    "extra_rounds": int,
    "patience": int,
    "seed": int,
    "wall_time": float,
    "polish_steps": int,
    "sandbox_timeout": float,
    "verify": bool,
    "precision": str,
    "agreement_tolerance": float,
}
LLM_KEYS = {
    "model": str,
    "api_base": str,
    "n_candidates": int,
    "temperature": float,
    "timeout": float,
    "max_retries": int,
    "max_tokens": int,
    "max_cost_usd": float,
}
TABLES = {"plant", "scenario", "uncertainty", "spec", "weights", "objective", "design", "llm"}


@dataclass(frozen=True)
class DesignConfig:
    plant: object
    scenario: Scenario
    batch: tuple | None
    objective: Objective
    design: dict
    llm: dict
    raw: dict


def load_config(path: Path | str | None = None) -> DesignConfig:
    path = Path(path) if path is not None else PAPER_CASE
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path} not found") from None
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
    plant = _build_plant(kind, p)
    tracking = isinstance(plant, TransferFunctionPlant)

    s = dict(raw.get("scenario", {}))
    exo_names = set(plant.exogenous_names)
    for k in s:
        if k not in SCENARIO_KEYS and k not in exo_names:
            raise ConfigError(
                f"unknown key scenario.{k}; allowed: {sorted(set(SCENARIO_KEYS) | exo_names)}"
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
            defaults = SCENARIO_DEFAULTS.get(type(plant).__name__, SCENARIO_DEFAULTS["boost"])
            if "control_period" in defaults:
                period = s.get("control_period", defaults["control_period"])
            else:
                period = s.get("control_period", 1.0 / float(plant.switching_frequency))
            scenario = Scenario.build(
                t_end=float(s.get("t_end", defaults["t_end"])),
                control_period=float(period),
                reference=_schedule(s.get("reference", defaults["reference"])),
                exogenous={n: _schedule(s.get(n, defaults.get(n, 0.0))) for n in exo_names},
                initial_state=s.get("initial_state"),
            )
        scenario.check(plant)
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
    for k, v in design.items():
        if k not in DESIGN_KEYS:
            raise ConfigError(f"unknown key design.{k}; allowed: {sorted(DESIGN_KEYS)}")
        _check_type(f"design.{k}", v, DESIGN_KEYS[k])
        if DESIGN_KEYS[k] is int and k != "seed" and v < (0 if k == "extra_rounds" else 1):
            raise ConfigError(f"design.{k} must be >= {0 if k == 'extra_rounds' else 1}, got {v}")
    if tracking:
        design.setdefault("start", "pi")
    llm = dict(raw.get("llm", {}))
    for k, v in llm.items():
        if k not in LLM_KEYS:
            raise ConfigError(f"unknown key llm.{k}; allowed: {sorted(LLM_KEYS)}")
        _check_type(f"llm.{k}", v, LLM_KEYS[k])
    return DesignConfig(plant, scenario, batch, objective, design, llm, raw)


# scenario defaults per plant class (the paper case for the converters)
SCENARIO_DEFAULTS = {
    "boost": {
        "t_end": 0.75,
        "reference": 100.0,
        "input_voltage": 50.0,
        "load_resistance": [[0.0, 50.0], [0.25, 100.0], [0.5, 50.0]],
    },
    "BoostCPLAveraged": {
        "t_end": 0.75,
        "reference": 100.0,
        "input_voltage": 50.0,
        "load_power": [[0.0, 100.0], [0.25, 200.0], [0.5, 100.0]],
    },
    "BuckBoostAveraged": {
        "t_end": 0.3,
        "reference": -48.0,
        "input_voltage": 24.0,
        "load_resistance": [[0.0, 24.0], [0.1, 12.0], [0.2, 24.0]],
    },
    "BuckBoostSwitched": {
        "t_end": 0.3,
        "reference": -48.0,
        "input_voltage": 24.0,
        "load_resistance": [[0.0, 24.0], [0.1, 12.0], [0.2, 24.0]],
    },
    "DCMotor": {
        "control_period": 1e-4,
        "t_end": 0.4,
        "reference": 300.0,
        "load_torque": [[0.0, 0.0], [0.2, 0.1]],
    },
    "BoostCPLSwitched": {
        "t_end": 0.75,
        "reference": 100.0,
        "input_voltage": 50.0,
        "load_power": [[0.0, 100.0], [0.25, 200.0], [0.5, 100.0]],
    },
    "PMSM": {
        "control_period": 1e-4,
        "t_end": 0.4,
        "reference": 300.0,
        "load_torque": [[0.0, 0.0], [0.2, 0.2]],
    },
}

TF_KEYS = {"num": list, "den": list, "delay": float, "gain": float, "input_limits": list}


def _build_plant(kind: str, p: dict):
    cls = PLANTS[kind]
    if cls is TransferFunctionPlant:
        for k, v in p.items():
            if k not in TF_KEYS:
                raise ConfigError(f"unknown key plant.{k}; {kind} takes {sorted(TF_KEYS)}")
            if TF_KEYS[k] is list:
                if not (isinstance(v, list) and v and all(_num(x) for x in v)):
                    raise ConfigError(f"plant.{k} must be a list of numbers, got {v!r}")
            else:
                _check_type(f"plant.{k}", v, float)
        for k in ("num", "den"):
            if k not in p:
                raise ConfigError(f"plant.{k} is required for plant.type = 'tf'")
        if "input_limits" in p and len(p["input_limits"]) != 2:
            raise ConfigError(f"plant.input_limits must be [low, high], got {p['input_limits']}")
        try:
            return cls(**p)
        except ValueError as e:
            raise ConfigError("plant: " + str(e).partition(": ")[2]) from None
    allowed = {f.name for f in fields(cls)}
    for k, v in p.items():
        if k not in allowed:
            raise ConfigError(f"unknown key plant.{k}; {kind} takes {sorted(allowed)}")
        _check_type(f"plant.{k}", v, float)
    try:
        return cls(
            **{k: float(v) for k, v in p.items()}
            if p
            else {"inductance": 1e-3, "capacitance": 1100e-6, "switching_frequency": 20e3}
        )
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
