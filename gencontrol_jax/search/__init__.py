"""Upper level: policies, sandbox, the design loop and its run store."""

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
