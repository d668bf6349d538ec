"""Upper level: policies, sandbox, the design loop and its run store."""

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # what static tools see: the names, imported eagerly
    from .diagnosis import Diagnosis as Diagnosis
    from .diagnosis import diagnose as diagnose
    from .history import Attempt as Attempt
    from .history import Candidate as Candidate
    from .history import History as History
    from .loop import DesignResult as DesignResult
    from .loop import DesignSettings as DesignSettings
    from .loop import design as design
    from .loop import resume as resume
    from .policies import AbstractPolicy as AbstractPolicy
    from .policies import DesignContext as DesignContext
    from .policies import RulePolicy as RulePolicy
    from .sandbox import check_source as check_source
    from .sandbox import load_controller_class as load_controller_class
    from .sandbox import smoke_test as smoke_test
    from .store import RunStore as RunStore
    from .store import load_best as load_best

#: each public name -> its module, imported on first use (PEP 562), as in the package's
#: own ``__init__``: ``gencontrol_jax.search.worker`` imports without the design loop
_LAZY = {
    "Diagnosis": ".diagnosis",
    "diagnose": ".diagnosis",
    "Attempt": ".history",
    "Candidate": ".history",
    "History": ".history",
    "DesignResult": ".loop",
    "DesignSettings": ".loop",
    "design": ".loop",
    "resume": ".loop",
    "AbstractPolicy": ".policies",
    "DesignContext": ".policies",
    "RulePolicy": ".policies",
    "check_source": ".sandbox",
    "load_controller_class": ".sandbox",
    "smoke_test": ".sandbox",
    "RunStore": ".store",
    "load_best": ".store",
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if name.startswith("_"):  # a probe (``__wrapped__``, ``__file__``): not a module
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    if module is not None:
        value = getattr(importlib.import_module(module, __name__), name)
    else:  # a subpackage or module (``gc.plants``, ``gc.metrics``), as an eager import had
        try:
            value = importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as e:
            if e.name != f"{__name__}.{name}":
                raise  # the module exists and failed to import one of its own imports
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    globals()[name] = value  # imported once: later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


#: the public names (``from gencontrol_jax.search import *``: a star import reads
#: ``__all__``, never ``__getattr__``)
__all__ = sorted(_LAZY)
