"""The bi-level design loop: propose -> check -> tune -> evaluate -> diagnose -> repeat.

:func:`design` starts a run in a run folder, :func:`resume` continues one. Every step
is appended to the run's event log as it happens; the per-attempt PRNG key is
``fold_in(seed, attempt_id)`` and the policies are deterministic given the history
(the LLM policy through its request cache), so a resumed run reaches the same result
as an uninterrupted one without repeating finished attempts.
"""

import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from ..controllers import TEMPLATES, template_source, templates_for
from ..implementation import Implementation
from ..objective import Objective
from ..scenario import nominal_values
from ..tuning import Problem
from ..verdict import planned_checks
from .attempt import AttemptJob
from .budget import Budget
from .cluster import Workers, executor
from .context import context_of
from .diagnosis import Diagnosis
from .errors import sanitize
from .history import Attempt, Candidate, History, rank
from .llm import LLMPolicy
from .policies import AbstractPolicy, RulePolicy, default_start
from .restricted import check_source
from .settings import DesignSettings
from .store import RunStore, load_best
from .verification import BaselinesBeside, tune_baselines, verification_of, verify_late
from .worker import Limits, WorkerFailure, discard_prestarted, prestart


@dataclass
class DesignResult:
    run_dir: Path
    history: History
    best: Attempt | None
    controller: object | None
    stop_reason: str
    verification: dict = field(default_factory=dict)
    usage: dict = field(default_factory=dict)

    @property
    def lineage(self) -> list[Attempt]:
        """The chain of attempts that led to the best one (oldest first)."""
        by_id = {a.id: a for a in self.history.attempts}
        chain, a = [], self.best
        while a is not None:
            chain.append(a)
            a = by_id.get(a.candidate.parent) if a.candidate.parent is not None else None
        return chain[::-1]


def _start_candidate(start: str) -> Candidate:
    if start in TEMPLATES:
        return Candidate(
            template_source(start), f"start from the {start} template", "start", None, "start"
        )
    return Candidate(start, "start from the user's controller", "start", None, "start")


class _Runner:
    def __init__(self, store: RunStore, policy: AbstractPolicy, progress: Callable | None):
        self.store = store
        self.config = store.config
        self.settings = DesignSettings(**self.config["settings"])
        probs = store.problem()
        self.nominal_problem, self.batch_problem = probs["nominal"], probs["batch"]
        self.nominal = self.config["nominal"]
        self.policy = policy
        self.progress = progress or (lambda e: None)
        if isinstance(policy, LLMPolicy):
            policy.on_call = lambda rec: self.emit("llm_call", **rec)
            policy.figure_of = self.waveform_png
        self.context = context_of(
            self.nominal_problem, self.nominal, self.nominal_problem.objective, self.batch_problem
        )
        self.leaves: dict[int, str] = {}  # attempt id -> serialised gains (base64)
        s = self.settings
        ray_options = (
            {"address": s.ray_address, "retries": s.worker_retries}
            if s.workers is Workers.RAY
            else {}
        )
        self.pool = executor(
            {"problems": probs, "nominal": self.nominal},
            limits=Limits(wall_time=s.sandbox_timeout, memory_mb=s.sandbox_memory_mb),
            workers=s.workers,
            **ray_options,
        )
        self.finalist_checks = (
            planned_checks(self.nominal_problem, precision=self.settings.precision)
            if self.settings.verify
            else ()
        )
        self.history = History()
        self.cache = {}  # (round, source) -> Attempt, from an interrupted previous session
        self.logged: set[int] = set()  # ids of the cached attempts whose record is logged
        self.rounds_done = 0
        self.elapsed_before = 0.0
        self.report_follows = False  # see design()
        self._emitting = threading.Lock()  # the comparison templates' thread emits too

    def emit(self, type_, **data):
        with self._emitting:  # one event at a time: the log's order is the progress order
            event = self.store.append(type_, **data)
            self.progress(event)
        return event

    def replay(self):
        """Rebuild the history of finished rounds from the event log."""
        done = {e["round"]: e for e in self.store.events("round_done")}
        finished: dict[int, Attempt] = {}
        for e in self.store.events():
            if e["type"] in ("attempt", "attempt_result"):  # the result: as its task ended
                a = Attempt.from_dict(e["attempt"])
                if a.round in done:
                    if e["type"] == "attempt":
                        finished[a.id] = a  # one per id (older folders may hold two)
                else:
                    self.cache[(a.round, a.candidate.source)] = a
                    if e["type"] == "attempt":
                        self.logged.add(a.id)
        self.history.attempts.extend(finished[i] for i in sorted(finished))
        for e in self.store.events("attempt_verified"):  # checks run after the rounds
            a = Attempt.from_dict(e["attempt"])
            if a.id < len(self.history.attempts):
                self.history.attempts[a.id] = a
        self.rounds_done = len(done)
        self.elapsed_before = max([d.get("elapsed", 0.0) for d in done.values()] or [0.0])
        if self.rounds_done:
            self.emit("resumed", rounds_done=self.rounds_done, attempts=len(self.history.attempts))

    def attempts(
        self, cands: list[Candidate], round_: int, done: Callable, *, last: bool = False
    ) -> None:
        """Check, tune and evaluate a round's candidates, handing each finished attempt
        to ``done`` in order as soon as it and those before it are finished (so a killed
        run loses no finished attempt). Their worker tasks go to the executor together
        (one after another locally, in parallel on Ray); every candidate of a round sees
        the history as it stood when the round began, so the result does not depend on
        which candidate finishes first."""
        base, best = len(self.history.attempts), self.history.best
        slots: list[Attempt | None] = []
        pending = []  # (slot, static check, task)
        for k, cand in enumerate(cands):
            ready = self._prepare(cand, round_, base + k, best)
            if isinstance(ready, Attempt):
                slots.append(ready)
            else:
                slots.append(None)
                pending.append((k, *ready))
        cursor = 0

        def flush():
            nonlocal cursor
            while cursor < len(slots) and slots[cursor] is not None:
                done(slots[cursor])
                cursor += 1

        def finished(i, res):
            k, static, _ = pending[i]
            slots[k] = self._finish(cands[k], round_, base + k, static, res)
            if cursor < k:  # kept for a resume until the attempts before it are done
                self.emit("attempt_result", attempt=slots[k].to_dict())
            flush()

        def event(i, e):
            if e.get("type") == "ran_on":  # where a cluster ran it
                self.emit("ran_on", id=base + pending[i][0], **{k: e[k] for k in e if k != "type"})
            else:
                self.worker_event(e)

        flush()
        self.pool.map([task for _, _, task in pending], event, finished, last=last)
        flush()

    def _prepare(self, cand: Candidate, round_: int, aid: int, best: Attempt | None):
        """An attempt that needs no worker (reused from an interrupted session, a reply
        without code, a source the static check refuses), or ``(static check, task)``."""
        cached = self.cache.get((round_, cand.source))
        if cached is not None and cached.id == aid:
            self.emit("attempt_reused", id=aid)
            return cached
        self.emit("proposal", id=aid, round=round_, candidate=cand.to_dict())
        if cand.reply_error:
            return Attempt(aid, round_, cand, failure=f"reply: {cand.reply_error}")
        static = check_source(cand.source)
        if not static.ok:
            self.emit(
                "check", id=aid, ok=False, stage=static.stage, reason=static.reason, info=None
            )
            return Attempt(aid, round_, cand, failure=f"check ({static.stage}): {static.reason}")
        parent = next((a for a in self.history.attempts if a.id == cand.parent and a.ok), None)
        s = self.settings
        job = AttemptJob(
            source=cand.source,
            aid=aid,
            seed=s.seed,
            population=s.population,
            generations=s.generations,
            swarms=s.swarms,
            polish_steps=s.polish_steps,
            retune_near_miss=s.retune_near_miss,
            parent_gains=dict(parent.gains) if parent else {},
            finalist_checks=self.finalist_checks,
            best_verified_cost=best.diagnosis.cost if best and best.diagnosis.passed else None,
            precision=s.precision,
            agreement_tolerance=s.agreement_tolerance,
        )
        return static, {"task": "attempt", "job": asdict(job)}

    def _finish(self, cand: Candidate, round_: int, aid: int, static, res) -> Attempt:
        """The attempt from its worker's reply (or the failure that ended the worker)."""
        if isinstance(res, WorkerFailure):  # hang, crash, memory, a lost node: run goes on
            self.emit("check", id=aid, ok=False, stage="worker", reason=str(res), info=None)
            return Attempt(
                aid, round_, cand, class_name=static.class_name, failure=f"check (worker): {res}"
            )
        if not res.get("ok"):
            stage, reason = res.get("stage", "worker"), sanitize(res.get("reason", ""), 300)
            prefix = "tuning failed" if stage == "tuning" else f"check ({stage})"
            return Attempt(
                aid,
                round_,
                cand,
                class_name=res.get("class_name") or static.class_name,
                failure=reason if stage == "tuning" else f"{prefix}: {reason}",
            )
        self.leaves[aid] = res["leaves"]
        return Attempt(
            aid,
            round_,
            cand,
            class_name=res["class_name"],
            ok=True,
            cost=float(res["cost"]),
            gains=res["gains"],
            unit_point=tuple(float(z) for z in res["unit_point"]),
            diagnosis=Diagnosis.from_dict(res["diagnosis"]),
            summary=res["summary"],
        )

    def waveform_png(self, a: Attempt) -> bytes:
        """The nominal waveforms of attempt ``a`` as a PNG (simulated in a worker, drawn
        here from the numbers), for a model that takes images."""
        from ..report.build import _waveforms

        spec = a.controller_spec()
        data = self.pool.run({"task": "waveforms", "controller": spec})
        if not data.get("ok"):
            raise RuntimeError(data.get("reason", "no waveforms"))
        plant = self.nominal_problem.plants
        return _waveforms(
            plant,
            {f"{a.class_name} (#{a.id})": data["waveforms"]},
            title=f"Nominal run of {a.class_name} (attempt #{a.id}, J = {a.cost:.4g})",
        )

    def worker_event(self, e: dict) -> None:
        """An event from a worker: logged (PSO generations only shown as progress)."""
        kind = e.pop("type", "")
        if kind == "generation":
            with self._emitting:  # (the templates' thread calls progress too)
                self.progress({"type": kind, **e})
        elif kind in ("check", "retuned", "tuned", "verification"):
            self.emit(kind, **e)

    def leaves_of(self, a: Attempt) -> str:
        """The serialised gains of an attempt (from its worker, or rebuilt in one)."""
        if a.id not in self.leaves:
            spec = a.controller_spec()
            self.leaves[a.id] = self.pool.run({"task": "leaves", "controller": spec})["leaves"]
        return self.leaves[a.id]

    def record(self, a: Attempt) -> None:
        """A finished attempt into the history and the event log (and the run's best
        controller files when it is the best design so far)."""
        prev = self.history.best
        self.history.attempts.append(a)
        if a.id not in self.logged:  # a reused attempt is in the log already
            self.emit("attempt", attempt=a.to_dict())
        if a.ok and (prev is None or rank(a) < rank(prev)):
            self.store.save_best(
                a.candidate.source,
                self.leaves_of(a),
                {
                    "id": a.id,
                    "class": a.class_name,
                    "cost": a.cost,
                    "gains": a.gains,
                    "summary": a.summary,
                    "diagnosis": a.diagnosis.to_dict(),
                },
            )

    def run(self) -> DesignResult:
        try:
            return self._run()
        finally:
            self.pool.close()

    def _run(self) -> DesignResult:
        self.emit("workers", **self.pool.description)
        beside = self._baselines_beside()
        try:
            return self._rounds(beside)
        except BaseException:
            if beside is not None:
                beside.cancel()
            raise

    def _prestart_report_worker(self) -> None:
        """The report's worker (a local pool, whatever ran the candidates) imports JAX
        while the run ends; the report's pool adopts it (:func:`prestart`: a no-op while
        one is prestarted). Only a head start: a worker that cannot start now fails in
        the report. A task that finds no spare worker adopts it instead (the finalist
        checks of a best design that had not reached them); the call after the rounds
        then starts another."""
        try:
            prestart()
        except Exception:
            discard_prestarted()

    def _baselines_beside(self) -> BaselinesBeside | None:
        """The comparison templates, started now beside the rounds (local workers); on
        Ray they run as a round of tasks after the design (``None``)."""
        s = self.settings
        if not s.baselines or s.workers is not Workers.LOCAL:
            return None
        return BaselinesBeside(
            self.pool.setup,
            self.pool.limits,
            s,
            self.context.templates,
            {e["template"] for e in self.store.events("baseline")},
            self.emit,
        )

    def _rounds(self, beside: BaselinesBeside | None) -> DesignResult:
        s = self.settings
        # tasks follow the rounds on this pool: the templates' round (on Ray)
        after = bool(s.baselines) and beside is None
        t0 = time.monotonic()
        budget = Budget(s)
        for r in range(self.rounds_done):  # the replayed rounds, counted as they ran
            budget.close_round(self.history, r)
        round_ = self.rounds_done
        while True:
            elapsed = self.elapsed_before + time.monotonic() - t0
            stop = budget.stop_reason(self.history, elapsed, self.policy.usage())
            if stop:
                break
            if round_ == 0:
                cands = [_start_candidate(s.start)]
            else:
                cands = self.policy.propose(self.history, self.context)
                self.emit(
                    "policy", round=round_, n_candidates=len(cands), usage=self.policy.usage()
                )
                if not cands:
                    met = self.history.best is not None and self.history.best.diagnosis.passed
                    stop = ("spec met; " if met else "") + "the policy has no further move"
                    break
            # the last round of a run with no task after it: no spare worker for its
            # last candidate (it would take a core from that candidate's swarm)
            last = budget.last_round(self.history) and not after
            todo = cands[: budget.room(self.history)]
            if self.report_follows and (
                last or len(self.history.attempts) + len(todo) >= s.max_attempts
            ):
                # the run's last round: the report's worker imports JAX beside it (its
                # candidate compiles on one core most of a first run), not after it
                self._prestart_report_worker()
            self.attempts(todo, round_, self.record, last=last)
            budget.close_round(self.history, round_)
            best = self.history.best
            self.emit(
                "round_done",
                round=round_,
                best_id=best.id if best else None,
                best_cost=best.cost if best else None,
                elapsed=self.elapsed_before + time.monotonic() - t0,
            )
            round_ += 1
        best = self.history.best
        if best is not None and best.diagnosis.verdict.pending:
            # the best design never reached the finalist checks (it failed the averaged
            # ones): run them anyway, so the report shows how it does on each model
            best = verify_late(self.pool, s, best, self.emit, self.worker_event, last=not after)
            self.history.attempts[best.id] = best
        verification = verification_of(best)
        if self.report_follows and best is not None:
            # (started in the last round already, unless a task since took it: the
            # finalist checks of a best design that had not reached them)
            self._prestart_report_worker()
        if beside is not None:
            beside.join()
        else:
            done = {e["template"] for e in self.store.events("baseline")}
            tune_baselines(self.pool, s, self.context.templates, done, self.emit)
        self.emit(
            "finished",
            stop_reason=stop,
            best_id=best.id if best else None,
            best_cost=best.cost if best else None,
            verdict=best.diagnosis.verdict.to_dict() if best else None,
            verification=verification,
            usage=self.policy.usage(),
            lineage=[
                a.id for a in DesignResult(self.store.root, self.history, best, None, stop).lineage
            ],
        )
        controller = load_best(self.store.root) if best else None
        return DesignResult(
            self.store.root, self.history, best, controller, stop, verification, self.policy.usage()
        )


def design(
    plant,
    scenario,
    objective: Objective | None = None,
    *,
    run_dir: Path | str,
    policy: AbstractPolicy | None = None,
    batch=None,
    settings: DesignSettings = DesignSettings(),
    progress: Callable[[dict], None] | None = None,
    extra_config: dict | None = None,
    implementation: Implementation | None = None,
    report_follows: bool = False,
) -> DesignResult:
    """Run the bi-level design loop on ``(plant, scenario)``.

    **Arguments:**

    - ``plant``, ``scenario``: the nominal case.
    - ``objective``: spec + weights (default: the paper's spec); ``design(*case, ...)``
      takes all three from a :class:`~gencontrol_jax.Case`.
    - ``run_dir``: the run folder (created; must not hold a run already).
    - ``policy``: :class:`RulePolicy` (default, offline) or an ``LLMPolicy``.
    - ``batch``: ``(plants, scenarios)`` from ``uncertainty_batch`` to tune and check on
      (the nominal case is always checked too).
    - ``settings``: :class:`DesignSettings` (budgets, swarm size, seed, start).
    - ``progress``: called with every event (dict) as it happens, one call at a time,
      from this thread or (the comparison templates' events) the thread that tunes them.
    - ``implementation``: ADC, noise, filter and PWM effects (``[implementation]`` of a
      config); every candidate is tuned and every check judged with them on, and the
      verdict says so (``None``: the ideal loop).
    - ``report_follows``: the caller builds the run's report next
      (:func:`gencontrol_jax.report.build_report`, from this thread): its worker is
      started as the run's last round begins (as the rounds end where no round was
      known to be the last), and the report adopts it (closed at exit if nothing does).

    Example::

        plant, scenario, objective = gc.paper_case()
        batch = gc.uncertainty_batch(
            plant, scenario, {"inductance": 0.3, "capacitance": 0.3, "input_voltage": 0.2})
        result = design(plant, scenario, objective, run_dir="runs/paper", batch=batch)
        result.best.class_name, result.best.diagnosis.passed
    """
    policy = policy or RulePolicy()
    if settings.workers is Workers.LOCAL:
        prestart()  # the first worker imports JAX while the problems are built and stored
    else:
        discard_prestarted()  # (the command's, for a run whose workers are elsewhere)
    try:
        store = _create(
            plant,
            scenario,
            objective,
            run_dir,
            policy,
            batch,
            settings,
            extra_config,
            implementation,
        )
        runner = _Runner(store, policy, progress)
    except BaseException:
        discard_prestarted()
        raise
    return _finish(runner, report_follows)


def _finish(runner: "_Runner", report_follows: bool) -> DesignResult:
    """``runner.run()``; then the prestarted worker is closed (one the run never
    needed), unless a report follows (the report's, or the run's own unused one)."""
    runner.report_follows = report_follows
    try:
        result = runner.run()
    except BaseException:
        discard_prestarted()
        raise
    if not report_follows:
        discard_prestarted()
    return result


def _create(plant, scenario, objective, run_dir, policy, batch, settings, extra_config, impl):
    """The run folder of a new design run, its settings and problems checked and stored."""
    objective = objective or Objective()
    fits = templates_for(plant)
    if settings.start is None:
        settings = replace(settings, start=default_start(plant))
    elif settings.start in TEMPLATES and settings.start not in fits:
        family = TEMPLATES[settings.start].family
        family = family if isinstance(family, tuple) else (family,)
        raise ValueError(
            f"design: the start template {settings.start!r} is written for "
            f"{' or '.join(f.__name__ for f in family)} plants; for "
            f"{type(plant).__name__} start from one of {', '.join(fits)}"
        )
    nominal_problem = Problem.build(plant, scenario, objective=objective, implementation=impl)
    batch_problem = (
        Problem.build(*batch, objective=objective, implementation=impl)
        if batch is not None
        else None
    )
    config = {
        "settings": asdict(settings),
        "policy": policy.name,
        "policy_settings": policy.settings(),
        "nominal": nominal_values(plant, scenario),
        "plant": plant.describe(),
        "implementation": impl.describe() if impl is not None else None,
        **(extra_config or {}),
    }
    return RunStore.create(run_dir, config, {"nominal": nominal_problem, "batch": batch_problem})


def resume(
    run_dir: Path | str,
    *,
    policy: AbstractPolicy | None = None,
    progress: Callable[[dict], None] | None = None,
    report_follows: bool = False,
) -> DesignResult:
    """Continue an interrupted run from its folder, reusing every finished attempt
    (``report_follows``: as for :func:`design`)."""
    store = RunStore(run_dir)
    if not store.events_path.exists():
        raise FileNotFoundError(f"{run_dir} holds no run (no events.jsonl)")
    finished = store.events("finished")
    if policy is None and store.config.get("policy") == RulePolicy.name:
        policy = RulePolicy(**store.config.get("policy_settings", {}))
    try:
        runner = _Runner(store, policy or RulePolicy(), progress)
    except BaseException:
        discard_prestarted()
        raise
    if runner.settings.workers is not Workers.LOCAL:
        discard_prestarted()  # the command's: this run's workers are elsewhere
    try:
        runner.replay()
    except BaseException:
        runner.pool.close()
        discard_prestarted()
        raise
    if finished and runner.rounds_done:
        runner.emit("resumed_finished_run")
    return _finish(runner, report_follows)
