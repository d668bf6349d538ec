"""A linear design from a TOML file: ``[plant]`` (a transfer function), an optional
``[uncertainty]``, ``[spec]`` in the continuous designer's terms and ``[linear]``
settings. Errors name the key.

    [plant]
    type = "tf"
    num = [2.0]
    den = [1.0, -1.0]
    input_limits = "none"

    [spec]
    phase_margin = 70.0            # deg, minimum
    settling_time = [1.0, 1.8]     # s: a window [low, high], or a maximum
    overshoot = 0.10
    steady_state_error = 0.02

    [linear]
    population = 48
    generations = 40
    structures = ["pi", "lead_lag", "pid_rolloff", "double_lead"]
"""

import dataclasses
import tomllib
from pathlib import Path

from ..config import ConfigError, build_config
from ..controllers import TEMPLATES
from ..controllers.base import AbstractContinuous
from ..plants import TransferFunctionPlant
from .design import LinearSettings, LinearSpec, split_batch

SPEC_KEYS = tuple(f.name for f in dataclasses.fields(LinearSpec))
SETTING_KEYS = ("population", "generations", "seed", "target_slack", "period_ratio", "structures")


def linear_design_inputs(raw: dict):
    """``(plant, members, spec, settings)`` from a parsed TOML table."""
    unknown = set(raw) - {"plant", "uncertainty", "spec", "linear", "scenario"}
    if unknown:
        raise ConfigError(
            f"unknown table(s) {sorted(unknown)}; a linear design takes [plant], "
            "[uncertainty], [spec], [linear]"
        )
    cfg = build_config({k: raw[k] for k in ("plant", "uncertainty") if k in raw})
    plant = cfg.plant
    if not isinstance(plant, TransferFunctionPlant):
        raise ConfigError(
            f"plant.type: the linear designer takes a transfer function (type = 'tf'), "
            f"got {type(plant).__name__}"
        )
    members = split_batch(cfg.batch[0]) if cfg.batch is not None else None
    spec_raw = dict(raw.get("spec", {}))
    for k, v in spec_raw.items():
        if k not in SPEC_KEYS:
            raise ConfigError(f"unknown key spec.{k}; allowed: {sorted(SPEC_KEYS)}")
        ok = isinstance(v, int | float) and not isinstance(v, bool)
        if k == "settling_time" and isinstance(v, list):
            ok = len(v) == 2 and all(isinstance(x, int | float) for x in v)
            spec_raw[k] = tuple(v)
        if not ok:
            raise ConfigError(f"spec.{k} must be a number, got {v!r}")
    if not spec_raw:
        raise ConfigError("[spec] is empty: give at least one limit, e.g. phase_margin = 60")
    try:
        spec = LinearSpec(**spec_raw)
    except ValueError as e:
        raise ConfigError("spec." + str(e).partition(": ")[2]) from None
    settings_raw = dict(raw.get("linear", {}))
    for k in settings_raw:
        if k not in SETTING_KEYS:
            raise ConfigError(f"unknown key linear.{k}; allowed: {sorted(SETTING_KEYS)}")
    if "structures" in settings_raw:
        names = settings_raw["structures"]
        continuous = [n for n, c in TEMPLATES.items() if issubclass(c, AbstractContinuous)]
        if not isinstance(names, list) or not names or any(n not in continuous for n in names):
            raise ConfigError(
                f"linear.structures must be a list of linear templates from {continuous}, "
                f"got {names!r}"
            )
        settings_raw["structures"] = tuple(TEMPLATES[n] for n in names)
    for k in ("population", "generations", "seed"):
        v = settings_raw.get(k)
        if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 0):
            raise ConfigError(f"linear.{k} must be a non-negative integer, got {v!r}")
    settings = LinearSettings(**settings_raw)
    if settings.population < 2 or settings.generations < 1:
        raise ConfigError("linear.population must be >= 2 and linear.generations >= 1")
    return plant, members, spec, settings


def load_linear(path) -> tuple:
    path = Path(path)
    if path.is_dir() or not path.exists():
        raise ConfigError(f"{path}: not a config file")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: malformed TOML: {e}") from None
    return linear_design_inputs(raw)
