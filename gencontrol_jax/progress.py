"""Progress display for design runs: a live rich view in a terminal, plain lines otherwise.

Both consume the design loop's events (``progress=`` callback of :func:`design`). The
live view shows the attempt count, the current structure, the best J and the spec
status, and a generation bar for the PSO run in progress; finished steps scroll above
it as log lines. When output is not a terminal (CI, a pipe, a file) every event that
matters becomes one plain line instead.
"""

import sys
import time

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn


def describe(e: dict) -> str | None:
    """One human line for an event, or ``None`` for events not worth a line."""
    kind = e["type"]
    if kind == "proposal":
        c = e["candidate"]
        return f"attempt {e['id']} ({c['origin']}, {c['move'] or 'new'}): {c['rationale'][:160]}"
    if kind == "check" and not e["ok"]:
        return f"  rejected at {e['stage']}: {e['reason']}"
    if kind == "tuned":
        gains = ", ".join(
            f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in e["gains"].items()
        )
        line = f"  tuned: J = {e['cost']:.4f}  [{gains}]  ({e['tune_s']:.1f} s)"
        swarms = e.get("swarm_costs") or []  # (logs from before restarts have none)
        if swarms:
            line += f"; best of {len(swarms)} swarms: " + " / ".join(f"{j:.4f}" for j in swarms)
        return line
    if kind == "attempt":
        a = e["attempt"]
        if a["ok"]:
            d = a["diagnosis"]
            facts = ", ".join(f["name"] for f in d["facts"]) or "none"
            verdict = (d.get("verdict") or {}).get("text") or (
                "spec met" if d["passed"] else "spec not met"
            )
            return f"  {a['class_name']}: {verdict}; findings: {facts}"
        if a["failure"].startswith("reply"):
            return f"  rejected: {a['failure']}"
        return None
    if kind == "round_done" and e["best_cost"] is not None:
        return f"round {e['round']} done: best J = {e['best_cost']:.4f} (attempt {e['best_id']})"
    if kind == "verification":
        checks = e.get("checks", [])
        return f"  finalist checks of attempt {e.get('id')} ({e.get('seconds', 0):.1f} s): " + (
            "; ".join(
                ("pass " if c["passed"] else "FAIL ")
                + c["kind"].replace("_", " ")
                + (f" (J {c['cost']:.4g})" if c.get("cost") is not None else "")
                for c in checks
            )
        )
    if kind == "finished":
        verdict = (e.get("verdict") or {}).get("text", "")
        return f"finished: {e['stop_reason']}" + (f"; best design: {verdict}" if verdict else "")
    if kind == "baseline":  # tuned beside the design, for the report's comparison
        verdict = "spec met" if e["passed"] else "spec not met"
        return f"  comparison template {e['template']}: J = {e['cost']:.4f}, {verdict}"
    if kind == "baseline_failed":
        return f"  comparison template {e['template']} failed: {e['reason']}"
    if kind == "policy_error":
        return f"policy error: {e['error']}"
    if kind == "resumed":
        return f"resumed after {e['rounds_done']} rounds ({e['attempts']} attempts)"
    return None


class PlainProgress:
    """One timestamped line per event that matters (for logs and CI)."""

    def __init__(self, stream=None):
        self.stream, self.t0 = stream or sys.stdout, time.monotonic()

    def __call__(self, e: dict) -> None:
        line = describe(e)
        if line:
            self.say(f"[{time.monotonic() - self.t0:6.1f} s] {line}")

    def say(self, line: str) -> None:
        print(line, file=self.stream, flush=True)

    def close(self) -> None:
        pass


class LiveProgress:
    """A rich live view: attempts, structure, best J, spec status, PSO generation bar."""

    def __init__(self, max_attempts: int, console: Console | None = None):
        self.console = console or Console()
        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=self.console,
            transient=False,
        )
        self.loop = self.progress.add_task("design", total=max_attempts)
        self.pso = self.progress.add_task("PSO", total=1, visible=False)
        self.best, self.structure, self.status = None, "-", "-"
        self.progress.start()

    def _describe_loop(self):
        best = f"{self.best:.4f}" if self.best is not None else "-"
        self.progress.update(
            self.loop, description=f"design  {self.structure:18s} best J {best}  spec {self.status}"
        )

    def __call__(self, e: dict) -> None:
        kind = e["type"]
        if kind == "generation":
            self.progress.update(
                self.pso,
                visible=True,
                total=e["of"],
                completed=e["generation"],
                description=f"PSO     attempt {e['id']}  best J {e['best']:.4f}",
            )
            return
        if kind == "check" and e["ok"] and e.get("info"):
            self.structure = e["info"]["class"]
        if kind == "attempt":
            a = e["attempt"]
            self.progress.advance(self.loop)
            self.progress.update(self.pso, visible=False)
            if a["ok"] and (self.best is None or a["cost"] < self.best):
                self.best = a["cost"]
                self.status = "MET" if a["diagnosis"]["passed"] else "not met"
        self._describe_loop()
        line = describe(e)
        if line:
            self.progress.console.print(line, highlight=False, markup=False)

    def say(self, line: str) -> None:
        self.progress.console.print(line, highlight=False, markup=False)

    def close(self) -> None:
        self.progress.stop()


def make_progress(max_attempts: int, *, live: bool | None = None):
    """Live view when stdout is a terminal (or ``live=True``), plain lines otherwise."""
    if live is None:
        live = sys.stdout.isatty()
    return LiveProgress(max_attempts) if live else PlainProgress()
