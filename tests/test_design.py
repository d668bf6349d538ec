"""The design loop on the paper case: rule-policy evolution, run store, kill and resume."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import gencontrol_jax as gc
from gencontrol_jax.search import DesignSettings, design, load_best, resume, worker
from gencontrol_jax.search.worker import Worker

UNCERTAINTY = {"inductance": 0.3, "capacitance": 0.3, "input_voltage": 0.2}


def events(run_dir):
    return [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines()]


WORKERS: list = []  # the workers the paper run started


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory, paper):
    plant, scenario, _ = paper
    run_dir = tmp_path_factory.mktemp("design") / "paper"
    start = Worker.__init__

    def counted(worker, setup, **kw):
        WORKERS.append(setup is None)  # True: started before its setup (prestarted)
        start(worker, setup, **kw)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Worker, "__init__", counted)
        res = design(
            plant,
            scenario,
            run_dir=run_dir,
            batch=gc.uncertainty_batch(plant, scenario, UNCERTAINTY),
            # (no comparison templates: nothing follows the rounds, as in design_time.py)
            settings=DesignSettings(population=32, generations=20, baselines=()),
        )
    return res


def test_a_run_starts_one_worker_per_attempt(paper_run):
    """One fresh worker per candidate, the first started before the run's problems
    were built, the next one started while the current one works, and none after the
    last (its round ends the run, the spec met, and no baseline follows: a spare would
    only take a core from the last swarm)."""
    assert paper_run.stop_reason == "spec met"
    assert not [e for e in events(paper_run.run_dir) if e["type"] == "baseline"]
    assert len(paper_run.history.attempts) == 4
    # the first started at design's first line, before its problems existed
    assert WORKERS == [True, False, False, False]
    assert not worker._PRESTARTED  # no report follows (report_follows=False): none left


def test_a_run_that_fails_ends_its_comparison_templates(tmp_path, paper, monkeypatch):
    """The comparison templates are tuned beside the rounds, by a thread and a worker of
    their own (running at the first candidate's check, its scheduling group at a
    lower priority: it takes mostly the CPU the candidate leaves); a run that ends with
    an error kills that worker (no template finishes) and ends that thread before it
    returns."""
    import threading

    from test_sandbox import _niceness, _workers

    from gencontrol_jax.search.verification import BASELINE_NICENESS

    plant, scenario, _ = paper
    before = _workers(mine=True)
    started, at_check, raised = [], [], []
    start = Worker.__init__

    def counted(w, *args, **kw):
        start(w, *args, **kw)
        started.append((threading.current_thread().name, w))

    def progress(e):
        if e["type"] == "check":
            at_check.append([(n, _niceness(w)) for n, w in started if w.proc.poll() is None])
            raised.append(time.monotonic())
            raise RuntimeError("the user's progress callback failed")

    monkeypatch.setattr(Worker, "__init__", counted)
    with pytest.raises(RuntimeError, match="progress callback"):
        design(
            plant,
            scenario,
            run_dir=tmp_path / "run",
            settings=DesignSettings(population=8, generations=3, max_attempts=2),
            progress=progress,
        )
    returned = time.monotonic()
    # alive at the check: the candidate's worker, its spare, the templates' worker
    low = BASELINE_NICENESS
    group = lambda n: n if Path("/proc/self/autogroup").exists() else None  # noqa: E731
    assert sorted(at_check[0]) == [
        ("MainThread", (group(0), 0)),
        ("MainThread", (group(0), 0)),
        ("gencontrol-baselines", (group(low), low)),
    ]
    # the templates' tuning was ended, not waited for
    assert not [e for e in events(tmp_path / "run") if e["type"].startswith("baseline")]
    assert returned - raised[0] < 5
    assert all(w.proc.poll() is not None for _, w in started)
    assert "gencontrol-baselines" not in {t.name for t in threading.enumerate()}
    deadline = time.monotonic() + 5  # (the sandbox's own processes exit after its init)
    while _workers(mine=True) - before and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _workers(mine=True) - before


def test_rule_policy_evolves_smc_to_adaptive(paper_run):
    res = paper_run
    lineage = res.lineage
    names = [a.class_name for a in lineage]
    assert names[0] == "SMC"
    assert "SMCBoundaryLayer" in names
    assert names.index("SMCBoundaryLayer") < len(names) - 1  # then something better
    assert names[-1] in ("AdaptiveSMC", "SuperTwisting", "CascadedPI")
    best = res.best
    assert best.diagnosis.passed and best.diagnosis.nominal_passed
    assert best.summary["nominal"]["overshoot"] < 0.05
    assert best.summary["batch"]["overshoot"] < 0.05
    assert best.summary["nominal"]["steady_state_error"] < 0.02
    assert best.summary["batch"]["steady_state_error"] < 0.02
    assert best.cost < res.history.attempts[0].cost
    for step in lineage[1:]:
        assert step.candidate.move and step.candidate.rationale
    # the boundary layer answered the chattering diagnosis of the plain SMC
    bl = next(a for a in lineage if a.class_name == "SMCBoundaryLayer")
    assert "chattering" in bl.candidate.rationale
    assert res.history.attempts[0].diagnosis.has("chattering")
    # the verdict is every check: the switched (PWM) model, the reference solver and
    # their agreement with the fast integrator passed too
    assert res.verification["switched_model"]["passed"]
    assert res.verification["reference_solver"]["passed"]
    assert best.diagnosis.verdict.verified and best.diagnosis.verdict.passed
    # containment changes no result: the lineage and J of the loop as it ran in-process
    # before the worker boundary (same objective, seeds and swarm; measured at 74047ff)
    assert names == ["SMC", "SMCBoundaryLayer", "AdaptiveSMC"]
    np.testing.assert_allclose([a.cost for a in lineage], [13.4347, 1.6355, 1.1719], rtol=2e-3)


def test_run_folder_records_everything_and_reloads(paper_run):
    res = paper_run
    evs = events(res.run_dir)
    kinds = {e["type"] for e in evs}
    assert {
        "run_started",
        "proposal",
        "check",
        "tuned",
        "attempt",
        "round_done",
        "verification",
        "finished",
    } <= kinds
    assert [e["seq"] for e in evs] == list(range(len(evs)))
    tuned = [e for e in evs if e["type"] == "tuned"]
    # a near miss is retuned with a second, seeded swarm of twice the generations,
    # kept only if better: its curve is then 40 generations long
    retuned = {e["id"]: e for e in evs if e["type"] == "retuned"}
    assert retuned  # the paper run's SuperTwisting is a near miss
    verified = {e["id"] for e in evs if e["type"] == "verification"}
    assert verified and len(verified) < len(tuned)
    for e in tuned:
        r = retuned.get(e["id"])
        kept_second = r is not None and r["second"] < r["first"]
        assert len(e["best_history"]) == (40 if kept_second else 20)
        if r is not None:  # both swarms' times are logged (the benchmark sums them)
            assert r["first_tune_s"] > 0 and r["tune_s"] > 0
            assert e["tune_s"] == (r["tune_s"] if kept_second else r["first_tune_s"])
        # one scoring program per attempt, a second swarm included (it runs the first
        # one's programs), compiled or loaded from an earlier run's programs (where the
        # workers keep programs: GENCONTROL_COMPILATION_CACHE=off logs none); the
        # optimiser's own programs at most once each (those of an earlier structure of
        # the same dimension are the worker's already)
        programs = e["programs"]
        ran = programs["compiled_functions"] + programs["loaded_functions"]
        assert ran.count("_score") == (1 if worker.compilation_cache_dir() else 0), programs
        assert all(ran.count(f) <= 1 for f in ("_init", "_ask", "_tell")), programs
        # scored by the swarm's own simulations: no evaluation program (the finalists'
        # checks run theirs: the switched model, the reference solver)
        if e["id"] not in verified:
            assert "_evaluate" not in ran, programs
    loaded = load_best(res.run_dir)
    assert type(loaded).__name__ == res.best.class_name
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(res.controller)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    summary = json.loads((res.run_dir / "best" / "summary.json").read_text())
    assert summary["cost"] == pytest.approx(res.best.cost)
    with pytest.raises(FileExistsError):
        design(*gc.paper_case(), run_dir=res.run_dir)


def test_killed_run_resumes_to_the_same_result(tmp_path, paper):
    args = ["--population", "16", "--generations", "6", "--max-attempts", "3", "--seed", "3"]
    killed = tmp_path / "killed"
    env = {**os.environ}
    proc = subprocess.Popen(
        [sys.executable, "-m", "gencontrol_jax.cli", "design", "--out", str(killed), *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=env,
        start_new_session=True,
    )
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline:
            log = killed / "events.jsonl"
            if log.exists() and any(
                e["type"] == "proposal" and e["id"] == 1 for e in events(killed)
            ):
                break
            assert proc.poll() is None, "the run ended before it could be killed"
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    before = events(killed)
    assert not any(e["type"] == "finished" for e in before)
    resumed = resume(killed)
    after = events(killed)
    assert after[: len(before)] == before  # append-only: no line lost or rewritten
    assert any(e["type"] == "resumed" for e in after)
    assert sum(e["type"] == "tuned" and e["id"] == 0 for e in after) == 1  # not repeated

    plant, scenario, _ = paper
    fresh = design(
        plant,
        scenario,
        run_dir=tmp_path / "fresh",
        batch=gc.uncertainty_batch(plant, scenario, UNCERTAINTY),
        settings=DesignSettings(population=16, generations=6, max_attempts=3, seed=3),
    )
    assert [a.class_name for a in resumed.history.attempts] == [
        a.class_name for a in fresh.history.attempts
    ]
    assert resumed.best.cost == pytest.approx(fresh.best.cost, rel=1e-6)
    assert resumed.best.gains == pytest.approx(fresh.best.gains, rel=1e-6)
    assert resumed.stop_reason == fresh.stop_reason


def test_rule_policy_grows_the_next_branch_when_the_best_has_no_move_left(paper_run):
    """The rule policy works on the same pool as the LLM policy: once every move from
    the best structure has been tried, it moves from the next-best structure."""
    from gencontrol_jax.search import History, RulePolicy
    from gencontrol_jax.search.context import context_of
    from gencontrol_jax.search.history import Attempt, Candidate
    from gencontrol_jax.tuning import Problem

    plant, scenario, _ = gc.paper_case()
    ctx = context_of(Problem.build(plant, scenario), gc.nominal_values(plant, scenario),
                     gc.Objective())  # fmt: skip
    history = History(list(paper_run.history.attempts))
    policy = RulePolicy()
    best = history.best
    first = policy.propose(history, ctx)
    assert first and first[0].parent == best.id
    # every move from the best tried (as rejected attempts): the next branch is grown
    n = len(history.attempts)
    for i, (_, source, _) in enumerate(policy._moves(best, ctx)):
        cand = Candidate(source, "tried", "rules", best.id)
        history.attempts.append(Attempt(n + i, 99, cand, failure="tried"))
    nxt = policy.propose(history, ctx)
    others = {a.id for a in history.pool(3)[1:]}
    assert nxt and nxt[0].parent in others
    assert RulePolicy(pool_size=1).propose(history, ctx) == []


def test_the_last_round_is_known_before_it_runs(paper_run):
    """The round after which the run stops for a met spec is known when it starts (so
    its last candidate's worker starts no spare), whatever that round finds."""
    from gencontrol_jax.search.budget import Budget
    from gencontrol_jax.search.history import History

    budget, history, answers = Budget(DesignSettings()), History(), []
    for r in range(4):
        answers.append(budget.last_round(history))
        history.attempts.extend(a for a in paper_run.history.attempts if a.round == r)
        budget.close_round(history, r)
    assert answers == [False, False, False, True]  # the spec met in rounds 1, 2 and 3
    usage = {"prompt_tokens": 0, "completion_tokens": 0, "cost_usd": 0.0}
    assert budget.stop_reason(history, 0.0, usage) == "spec met"
