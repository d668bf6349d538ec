"""Records of the design loop: candidates and what became of them."""

from dataclasses import asdict, dataclass, field

from .diagnosis import Diagnosis


@dataclass(frozen=True)
class Candidate:
    """A proposed structure: source code plus why it was proposed and from what."""

    source: str
    rationale: str
    origin: str  # "start", "rules", "llm:<model>"
    parent: int | None = None  # iteration id of the structure it modifies
    move: str = ""
    reply_error: str = ""  # set when an LLM reply had no usable code

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Attempt:
    """One candidate through check, tuning and evaluation."""

    id: int
    round: int
    candidate: Candidate
    class_name: str = ""
    ok: bool = False
    failure: str = ""  # why it was rejected (check or tuning)
    cost: float = float("inf")
    gains: dict = field(default_factory=dict)
    unit_point: tuple = ()
    diagnosis: Diagnosis | None = None
    summary: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["diagnosis"] = self.diagnosis.to_dict() if self.diagnosis else None
        return d

    def controller_spec(self) -> dict:
        """How a worker rebuilds this attempt's controller: its source, its tuned gains
        (exactly the values scored) and its unit-cube point."""
        return {
            "source": self.candidate.source,
            "unit_point": list(self.unit_point),
            "gains": dict(self.gains),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Attempt":
        d = dict(d)
        d["candidate"] = Candidate(**d["candidate"])
        d["diagnosis"] = Diagnosis.from_dict(d["diagnosis"]) if d["diagnosis"] else None
        d["unit_point"] = tuple(d["unit_point"])
        return cls(**d)


def rank(a: Attempt) -> tuple[bool, float]:
    """Sort key of a design: every check passed first, then the lower J."""
    return (not (a.diagnosis is not None and a.diagnosis.passed), a.cost)


@dataclass
class History:
    attempts: list[Attempt] = field(default_factory=list)

    @property
    def successful(self) -> list[Attempt]:
        return [a for a in self.attempts if a.ok]

    @property
    def best(self) -> Attempt | None:
        """The best design: the lowest J among those that passed every check they went
        through, else the lowest J."""
        ok = self.successful
        return min(ok, key=rank) if ok else None

    @property
    def last(self) -> Attempt | None:
        return self.attempts[-1] if self.attempts else None

    def tried_sources(self) -> set[str]:
        return {a.candidate.source for a in self.attempts}

    def tried_classes(self) -> set[str]:
        return {a.class_name for a in self.attempts if a.class_name}

    def pool(self, size: int = 3) -> list[Attempt]:
        """The best attempt of each of the ``size`` best distinct structures (by class
        name), best first: the branches a policy may grow."""
        out: dict[str, Attempt] = {}
        for a in sorted(self.successful, key=rank):
            out.setdefault(a.class_name, a)
        return list(out.values())[:size]

    def stale_rounds(self) -> int:
        """Rounds since the best design was found (0 in the round that found it)."""
        best, last = self.best, self.last
        return 0 if best is None or last is None else last.round - best.round
