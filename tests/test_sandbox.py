"""Untrusted candidates: a corpus of hostile or broken code is rejected or contained."""

from pathlib import Path

import pytest

import gencontrol_jax as gc
from gencontrol_jax.search import (
    AbstractPolicy,
    Candidate,
    DesignSettings,
    check_source,
    design,
    smoke_test,
)
from gencontrol_jax.search.sandbox import SandboxError, load_controller_class

CORPUS = Path(__file__).parent / "hostile"
# candidate -> a phrase the one-line reason must contain
EXPECTED = {
    "import_os": "import of 'os'",
    "import_subprocess": "import of 'subprocess'",
    "import_socket": "import of 'socket'",
    "from_os_import": "import from 'os'",
    "importlib": "import of 'importlib'",
    "open_file": "use of 'open'",
    "dunder_import": "dunder name '__import__'",
    "mro_walk": "private/dunder attribute '__",
    "getattr_escape": "use of 'getattr'",
    "eval_call": "use of 'eval'",
    "exec_call": "use of 'exec'",
    "globals_access": "use of 'globals'",
    "dunder_string": "containing '__'",
    "builtins_name": "dunder name '__builtins__'",
    "module_level_code": "only imports, constants, functions and one class",
    "relative_import": "import from '.'",
    "syntax_error": "syntax error",
    "two_classes": "exactly one class",
    "jax_private": "attribute '_src'",
    "no_controller_subclass": "exactly one AbstractController subclass",
    "missing_default": "classmethod default",
    "nan_law": "non-finite input",
    "wrong_output_shape": "shape (3,)",
    "state_changes_structure": "different structure",
    "gain_not_bounded": "array field 'hidden' has no bound",
    "raises_at_trace": "not today",
    "infinite_loop_at_trace": "timed out",
    "memory_bomb": "memory",
    "recursion_bomb": "RecursionError",
}
STATIC = {
    n
    for n in EXPECTED
    if n
    not in {
        "no_controller_subclass",
        "missing_default",
        "nan_law",
        "wrong_output_shape",
        "state_changes_structure",
        "gain_not_bounded",
        "raises_at_trace",
        "infinite_loop_at_trace",
        "memory_bomb",
        "recursion_bomb",
    }
}


def test_corpus_is_complete():
    assert {p.stem for p in CORPUS.glob("*.py")} == set(EXPECTED)
    assert len(EXPECTED) >= 20


@pytest.mark.parametrize("name", sorted(STATIC))
def test_static_rejections(name):
    res = check_source((CORPUS / f"{name}.py").read_text())
    assert not res.ok
    assert EXPECTED[name] in res.reason, res.reason
    with pytest.raises(SandboxError):
        load_controller_class((CORPUS / f"{name}.py").read_text())


@pytest.mark.parametrize("name", sorted(set(EXPECTED) - STATIC))
def test_contained_in_the_child_process(name, paper, nominal):
    plant, scenario = paper
    source = (CORPUS / f"{name}.py").read_text()
    assert check_source(source).ok  # passes the static check: only running it shows the flaw
    res = smoke_test(source, plant, scenario, nominal, timeout=25, memory_mb=2500)
    assert not res.ok
    assert EXPECTED[name] in res.reason, res.reason
    assert "\n" not in res.reason


def test_templates_pass_and_load(paper, nominal):
    plant, scenario = paper
    res = smoke_test(gc.template_source("adaptive_smc"), plant, scenario, nominal)
    assert res.ok and res.info["gains"] == ["kv", "K0", "phi", "gamma_K", "gamma_i"]
    cls = load_controller_class(gc.template_source("adaptive_smc"))
    assert cls.__name__ == "AdaptiveSMC" and cls is not gc.get_template("adaptive_smc")


class Scripted(AbstractPolicy):
    """Proposes hostile candidates first, then a good one (test double of a policy)."""

    name = "scripted"

    def __init__(self, names):
        self.queue = [(CORPUS / f"{n}.py").read_text() for n in names]
        self.queue.append(gc.template_source("smc_boundary_layer"))

    def propose(self, history, context):
        if not self.queue:
            return []
        return [
            Candidate(
                self.queue.pop(0),
                "scripted",
                "scripted",
                history.best.id if history.best else None,
                "scripted",
            )
        ]


def test_design_run_carries_on_past_hostile_candidates(paper, tmp_path):
    plant, scenario = paper
    names = ["import_os", "mro_walk", "nan_law", "infinite_loop_at_trace"]
    settings = DesignSettings(
        population=8,
        generations=3,
        max_attempts=6,
        extra_rounds=10,
        patience=10,
        verify=False,
        sandbox_timeout=20,
    )
    res = design(
        plant, scenario, run_dir=tmp_path / "run", policy=Scripted(names), settings=settings
    )
    attempts = res.history.attempts
    assert [a.ok for a in attempts] == [True, False, False, False, False, True]
    for a, n in zip(attempts[1:5], names):
        assert EXPECTED[n] in a.failure
    assert res.best.class_name in ("SMC", "SMCBoundaryLayer")
    assert res.stop_reason in ("the policy has no further move", "attempt budget (6) used")
