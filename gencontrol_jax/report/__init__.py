"""Plots and the performance report of a design run (reads the run folder only)."""


def __getattr__(name: str):
    # the report's builder imports matplotlib (~2 s): imported when asked for, so that
    # importing a plot helper (:mod:`.plots`, re-exported by ``gencontrol_jax.analysis``)
    # in a worker costs no figure machinery
    if name == "build_report":
        from .build import build_report

        return build_report
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["build_report"]
