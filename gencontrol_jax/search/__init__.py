"""Upper level: policies, sandbox, the design loop and its run store."""

from typing import TYPE_CHECKING

from .._lazy import lazy_names as _lazy_names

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


__getattr__, __dir__ = _lazy_names(__name__, _LAZY)


#: the public names (``from gencontrol_jax.search import *``: a star import reads
#: ``__all__``, never ``__getattr__``)
__all__ = sorted(_LAZY)
