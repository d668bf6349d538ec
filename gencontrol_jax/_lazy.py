"""A package's public names imported on first use (PEP 562), one mechanism for the
package and its subpackages: ``import gencontrol_jax`` costs no JAX import, so the
``gencontrol`` command can start the run's first candidate worker at once."""

import importlib


def lazy_names(package: str, table: dict[str, str | None]):
    """``(__getattr__, __dir__)`` for ``package``: ``table`` maps each public name to
    the module (relative to ``package``) it is imported from; any other name that is a
    module of the package (``gc.metrics``) is imported as an eager import had it."""
    namespace = importlib.import_module(package).__dict__

    def __getattr__(name: str):
        if name.startswith("_"):  # a probe (``__wrapped__``, ``__file__``): not a module
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        module = table.get(name)
        if module is not None:
            value = getattr(importlib.import_module(module, package), name)
        else:
            try:
                value = importlib.import_module(f".{name}", package)
            except ModuleNotFoundError as e:
                if e.name != f"{package}.{name}":
                    raise  # the module exists and failed to import one of its own imports
                raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        namespace[name] = value  # imported once: later lookups skip this function
        return value

    def __dir__() -> list[str]:
        return sorted({*namespace, *table})

    return __getattr__, __dir__
