"""Candidate workers on Ray (``workers = "ray"``): a round's candidates run in parallel
as Ray tasks, each starting the same sandboxed worker on its node; a worker killed
mid-tune is retried and the run ends with the same result as the local run; retries
are bounded; a SIGKILLed driver resumes from its folder to the same result.

A local Ray instance with 2 CPUs (``ray.init(num_cpus=2)``) stands in for a cluster.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

import gencontrol_jax as gc  # noqa: E402
from gencontrol_jax.search import DesignSettings, RulePolicy, RunStore, design, resume  # noqa: E402
from gencontrol_jax.search.cluster import RayPool, Workers, init_ray  # noqa: E402

SMALL = dict(
    population=8, generations=3, max_attempts=3, extra_rounds=2, verify=False, baselines=()
)


@pytest.fixture(scope="module")
def cluster():
    init_ray(num_cpus=2)
    yield
    ray.shutdown()


def _outcome(result):
    return [(a.id, a.round, a.class_name, a.ok, a.cost) for a in result.history.attempts]


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """The reference: the same design with local worker processes."""
    plant, scenario, _ = gc.paper_case()
    return design(
        plant,
        scenario,
        run_dir=tmp_path_factory.mktemp("local") / "run",
        policy=RulePolicy(n_candidates=2),
        settings=DesignSettings(**SMALL),
    )


def _events(run: Path) -> list[dict]:
    return RunStore(run).events()  # a torn last line (a killed writer) is skipped


def _relays() -> list[int]:
    """Ray worker processes executing a relay task right now (Ray titles them)."""
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if (p / "cmdline").read_bytes().startswith(b"ray::_relay"):
                    out.append(int(p.name))
            except OSError:
                pass
    return out


def _kill_one_relay_when(run: Path, ready, killed: list, together: list, timeout=240.0):
    """Once ``ready(events)`` holds and two Ray workers are running a task at the same
    time (a round's two candidates in parallel), SIGKILL the first of them; ``together``
    gets the pids seen running at once. A Ray worker's title is ray::_relay from its
    task's start to its reply, which includes the sandboxed worker's start: seconds."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if ready(_events(run)):
            pids = _relays()
            if len(pids) >= 2:
                together.extend(pids)
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
                return
        time.sleep(0.02)


def _round_one_started(events):
    return any(e["type"] == "proposal" and e["id"] == 1 for e in events)


def _warm_two_ray_workers():
    """Two Ray worker processes import the library at the same time (a relay task's
    import), so that a round's two tasks start together: a cold Ray worker takes seconds
    to import it, longer than the small design's tasks run with warm caches, and the
    round's second task would then start only after the first had ended."""

    def warm(seconds):  # defined here: Ray ships it by value
        import gencontrol_jax.search.cluster  # noqa: F401

        time.sleep(seconds)
        return os.getpid()

    task = ray.remote(num_cpus=1)(warm)
    pids = ray.get([task.remote(2.0) for _ in range(2)], timeout=300)
    assert len(set(pids)) == 2, pids


def _design_killing_one_worker(run: Path, retries: int):
    """The small design with two candidates per round on Ray, one Ray worker SIGKILLed
    once round 1 has started and both its candidates run: ``(result, [killed pid],
    [pids running at once])``."""
    _warm_two_ray_workers()
    killed: list[int] = []
    together: list[int] = []
    watcher = threading.Thread(
        target=_kill_one_relay_when, args=(run, _round_one_started, killed, together), daemon=True
    )
    watcher.start()
    plant, scenario, _ = gc.paper_case()
    res = design(
        plant,
        scenario,
        run_dir=run,
        policy=RulePolicy(n_candidates=2),
        settings=DesignSettings(**SMALL, workers="ray", worker_retries=retries),
    )
    watcher.join()
    return res, killed, together


def test_ray_round_runs_in_parallel_and_survives_a_killed_worker(cluster, local_run, tmp_path):
    """Two candidates per round on two Ray workers; one worker is SIGKILLed mid-tune:
    Ray retries its task and the run ends with exactly the local run's attempts."""
    run = tmp_path / "run"
    res, killed, together = _design_killing_one_worker(run, retries=2)
    assert killed, "round 1's two candidates never ran at the same time on two Ray workers"
    assert _outcome(res) == _outcome(local_run)
    assert [a.round for a in res.history.attempts] == [0, 1, 1]
    assert res.best.id == local_run.best.id and res.best.cost == local_run.best.cost
    events = _events(run)
    workers = next(e for e in events if e["type"] == "workers")
    assert workers["executor"] == Workers.RAY and workers["isolation"] in ("bubblewrap", "process")
    ran_on = {e["id"]: e["pid"] for e in events if e["type"] == "ran_on"}
    assert sorted(ran_on) == [0, 1, 2]
    # the killed worker answered nothing in round 1 (it may have run round 0 before)
    assert killed[0] not in (ran_on[1], ran_on[2])
    # the round's two tasks ran at the same time on two Ray workers (seen by the watcher
    # before its kill; the killed task's retry waits for a new Ray worker, so the spans
    # of the tasks' last tries need not overlap)
    assert len(set(together)) >= 2, together
    from gencontrol_jax.report.build import _ran_on_text

    assert "task(s) on" in _ran_on_text(events)


def test_ray_retries_are_bounded(cluster, tmp_path):
    """With no retries, a killed worker's candidate is a failed attempt naming the lost
    worker, and the run goes on to its next candidate."""
    run = tmp_path / "run"
    res, killed, _ = _design_killing_one_worker(run, retries=0)
    assert killed
    failed = [a for a in res.history.attempts if not a.ok]
    assert len(failed) == 1 and "Ray worker lost after 0 retries" in failed[0].failure
    assert failed[0].round == 1
    assert len(res.history.attempts) == 3 and res.best is not None


DRIVER = """
import sys
import gencontrol_jax as gc
from gencontrol_jax.search import DesignSettings, RulePolicy, design
plant, scenario, _ = gc.paper_case()
design(plant, scenario, run_dir=sys.argv[1], policy=RulePolicy(n_candidates=2),
       settings=DesignSettings(**{SMALL!r}, workers="ray"))
"""


def test_sigkilled_ray_driver_resumes_to_the_local_result(cluster, local_run, tmp_path):
    """The design process is SIGKILLed while a round runs on Ray; `resume` continues
    from the folder (finished attempts reused, not re-run) and ends with the local
    run's attempts."""
    run = tmp_path / "run"
    env = {**os.environ, "RAY_ADDRESS": ""}  # the driver starts its own local instance
    proc = subprocess.Popen(
        [sys.executable, "-c", DRIVER.replace("{SMALL!r}", repr(SMALL)), str(run)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 300 and proc.poll() is None:
            if _round_one_started(_events(run)):
                break
            time.sleep(0.1)
        assert proc.poll() is None, "the driver ended before its second round"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # whatever the driver left behind
        except ProcessLookupError:
            pass
    before = _events(run)
    assert not any(e["type"] == "finished" for e in before)
    res = resume(run)  # the run's own settings: Ray workers, two candidates per round
    assert _outcome(res) == _outcome(local_run)
    after = _events(run)[len(before) :]
    assert any(e["type"] == "resumed" for e in after)
    assert not any(e["type"] == "proposal" and e["id"] == 0 for e in after)  # reused


def test_interrupted_round_resumes_without_duplicates(local_run, tmp_path):
    """A run stopped after the first of a round's two attempts was logged: the resume
    reuses it (logged once, not again), runs the second, and ends with the local run's
    attempts; a second resume of the finished run changes nothing."""
    import shutil

    from gencontrol_jax.search import RunStore

    run = tmp_path / "run"
    shutil.copytree(local_run.run_dir, run)
    lines = (run / "events.jsonl").read_text().splitlines(keepends=True)
    cut = next(
        i
        for i, x in enumerate(lines)
        if json.loads(x)["type"] == "attempt" and json.loads(x)["attempt"]["id"] == 1
    )
    (run / "events.jsonl").write_text("".join(lines[: cut + 1]))
    res = resume(run)
    assert _outcome(res) == _outcome(local_run)
    events = _events(run)
    assert [e["id"] for e in events if e["type"] == "attempt_reused"] == [1]
    assert [e["attempt"]["id"] for e in events if e["type"] == "attempt"] == [0, 1, 2]
    assert [a.id for a in RunStore(run).attempts()] == [0, 1, 2]
    again = resume(run)
    assert _outcome(again) == _outcome(local_run)
    assert [a.id for a in RunStore(run).attempts()] == [0, 1, 2]


def test_a_weaker_node_refuses_the_task(monkeypatch):
    """A node whose sandbox is weaker than the design process's runs nothing and says
    what to do; the numeric environment of the design process reaches the node's
    workers in place of the node's own."""
    from gencontrol_jax.search import cluster as cl
    from gencontrol_jax.search import worker as wk

    monkeypatch.setattr(wk, "isolation", lambda prefer="auto": wk.Isolation.PROCESS)
    cl._close_node_pools()
    reply = cl._relay("k", {}, {"task": "leaves"}, wk.Limits(), {}, "bubblewrap")
    cl._close_node_pools()
    assert (
        reply["node_refused"]
        and "weaker than the design process's bubblewrap" in (reply["failure"])
    )
    env = wk.scrubbed_environment(
        Path("/tmp"), {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    )
    assert env["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2"
    assert "GENCONTROL_HOST_DEVICES" not in env and env["JAX_PLATFORMS"] == "cpu"


def test_ray_pool_reports_a_worker_limit_as_the_tasks_failure(cluster):
    """A limit the sandboxed worker hits on its node (here: a 0.5 s wall-time limit,
    shorter than the worker's start) comes back as that task's WorkerFailure."""
    from gencontrol_jax.search.worker import Limits, WorkerFailure

    plant, scenario, _ = gc.paper_case()
    problem = gc.Problem.build(plant, scenario)
    pool = RayPool(
        {"problems": {"nominal": problem, "batch": None}, "nominal": {}},
        limits=Limits(wall_time=0.5),
        retries=1,
    )
    try:
        out = pool.map([{"task": "leaves", "controller": {"source": "x", "unit_point": []}}])
        assert isinstance(out[0], WorkerFailure) and "timed out after" in str(out[0])
        assert pool.description["executor"] == "ray" and pool.slots == 2
    finally:
        pool.close()


def test_ray_missing_is_one_line(monkeypatch):
    """Without Ray installed, workers = "ray" fails with what to install."""
    import builtins

    from gencontrol_jax.search import cluster as cl

    real = builtins.__import__

    def no_ray(name, *a, **k):
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(ImportError, match=r"pip install -e '\.\[cluster\]'"):
        cl.import_ray()


def test_workers_setting_is_checked():
    with pytest.raises(ValueError, match="workers must be one of local, ray"):
        DesignSettings(workers="slurm")
    assert DesignSettings(workers="ray").workers is Workers.RAY
