"""When a design run stops: its budgets and the round counters they read.

One :class:`Budget` is advanced round by round, the same way by the live loop and by
the replay of a resumed run (so a resumed run stops where the uninterrupted one would).
"""

import math
from dataclasses import dataclass

from .history import History, rank
from .settings import DesignSettings


@dataclass
class Budget:
    settings: DesignSettings
    best_key: tuple[bool, float] = (True, math.inf)  # rank of the best design so far
    stale: int = 0  # rounds in a row without a better design
    passed_rounds: int = 0  # rounds in a row that ended with a design that passes

    def close_round(self, history: History, round_: int) -> bool:
        """Advance the counters past ``round_`` (its attempts are in ``history``);
        whether it found a better design than every round before it."""
        this = [rank(a) for a in history.successful if a.round == round_]
        improved = bool(this) and min(this) < self.best_key
        if improved:
            self.best_key = min(this)
        self.stale = 0 if improved else self.stale + 1
        best = min((a for a in history.successful if a.round <= round_), key=rank, default=None)
        passed = best is not None and best.diagnosis.passed
        self.passed_rounds = self.passed_rounds + 1 if passed else 0
        return improved

    def stop_reason(self, history: History, elapsed: float, usage: dict) -> str:
        """Why the run stops before its next round ("" while it goes on)."""
        s = self.settings
        best = history.best
        if best is not None and best.diagnosis.passed and self.passed_rounds > s.extra_rounds:
            return "spec met"
        if len(history.attempts) >= s.max_attempts:
            return f"attempt budget ({s.max_attempts}) used"
        if s.wall_time is not None and elapsed >= s.wall_time:
            return f"wall-time budget ({s.wall_time:g} s) used"
        tokens = usage["prompt_tokens"] + usage["completion_tokens"]
        if s.max_tokens is not None and tokens >= s.max_tokens:
            return f"token budget ({s.max_tokens}) used"
        if s.max_cost_usd is not None and usage["cost_usd"] >= s.max_cost_usd:
            return f"cost budget (${s.max_cost_usd:g}) used"
        if self.stale >= s.patience:
            return f"no improvement for {s.patience} rounds"
        return ""

    def last_round(self, history: History) -> bool:
        """Is the next round certainly the last? The best design passes and one more
        round that ends with it passing stops the run, whatever that round finds (the
        best design can only be replaced by a better one, which passes too)."""
        best = history.best
        return (
            best is not None
            and best.diagnosis.passed
            and self.passed_rounds + 1 > self.settings.extra_rounds
        )

    def room(self, history: History) -> int:
        """How many candidates the next round may still try (at least one)."""
        return max(1, self.settings.max_attempts - len(history.attempts))
