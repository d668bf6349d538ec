"""The LLM path end to end through litellm itself, offline.

Two transports: litellm's ``mock_response`` and a small OpenAI-compatible server on
127.0.0.1 (``tests/llm_server.py``) serving replies recorded under ``tests/llm_replies``.
"""

import json
from pathlib import Path

import pytest
from llm_server import FakeOpenAI

import gencontrol_jax as gc
from gencontrol_jax.search import DesignSettings, History, design
from gencontrol_jax.search.context import context_of
from gencontrol_jax.search.llm import LLMError, LLMPolicy, extract_code
from gencontrol_jax.tuning import Problem

REPLIES = Path(__file__).parent / "llm_replies"


def reply(name):
    return json.loads((REPLIES / f"{name}.json").read_text())["content"]


@pytest.fixture
def server():
    s = FakeOpenAI()
    yield s
    s.close()


@pytest.fixture(scope="module")
def context():
    plant, sc, _ = gc.paper_case()
    return context_of(Problem.build(plant, sc), gc.nominal_values(plant, sc), gc.Objective())


def test_code_extraction():
    assert "class AdaptiveSMC" in extract_code(reply("good"))
    assert extract_code(reply("no_code")) is None
    assert extract_code("```python\nx = 1\n```") is None  # a block without a class


def test_mock_response_good_structure(context, tmp_path):
    policy = LLMPolicy("openai/gpt-4o", mock_response=reply("good"), cache_dir=tmp_path)
    (cand,) = policy.propose(History(), context)
    assert "class AdaptiveSMC(AbstractController)" in cand.source
    assert "adaptive load-current estimate" in cand.rationale
    assert cand.origin == "llm:openai/gpt-4o" and not cand.reply_error
    u = policy.usage()
    assert u["calls"] == 1 and u["prompt_tokens"] > 0 and u["completion_tokens"] > 0
    # the request went through the prompt templates in prompts/
    system = policy.calls[0]["messages"][0]["content"]
    assert "BoostAveraged" in system and "AbstractController" in system


def test_mock_response_provider_error_is_an_llm_error(context):
    policy = LLMPolicy(
        "openai/gpt-4o", mock_response=Exception("boom"), max_retries=1, backoff=0.01
    )
    with pytest.raises(LLMError):
        policy.propose(History(), context)


def test_server_error_then_success_is_retried(server, context, tmp_path):
    server.queue += [503, "good"]
    policy = LLMPolicy(
        "openai/fake-model", api_base=server.url, api_key="test", backoff=0.01, cache_dir=tmp_path
    )
    (cand,) = policy.propose(History(), context)
    assert "class AdaptiveSMC" in cand.source
    assert len(server.requests) == 2
    assert policy.calls[-1]["retries"] == 1
    assert policy.usage()["prompt_tokens"] == 1200


def test_cached_repeat_makes_no_request(server, context, tmp_path):
    server.queue += ["good"]
    kw = dict(api_base=server.url, api_key="test", cache_dir=tmp_path)
    first = LLMPolicy("openai/fake-model", **kw).propose(History(), context)
    again = LLMPolicy("openai/fake-model", **kw)
    second = again.propose(History(), context)
    assert len(server.requests) == 1
    assert first[0].source == second[0].source
    assert again.usage()["cached_calls"] == 1 and again.usage()["prompt_tokens"] == 0


def test_design_loop_with_llm_replies(server, tmp_path):
    """Rounds: start (SMC) -> a reply with no code -> (repair prompt) code that fails
    to trace -> (repair prompt) a good structure. Every step is recorded; the run goes on."""
    server.queue += ["no_code", "fails_to_trace", "good"]
    plant, scenario, _ = gc.paper_case()
    policy = LLMPolicy(
        "openai/fake-model", api_base=server.url, api_key="test", cache_dir=tmp_path / "cache"
    )
    settings = DesignSettings(
        population=8,
        generations=3,
        max_attempts=4,
        extra_rounds=5,
        verify=False,
        sandbox_timeout=120,
    )
    res = design(plant, scenario, run_dir=tmp_path / "run", policy=policy, settings=settings)
    attempts = res.history.attempts
    assert [a.ok for a in attempts] == [True, False, False, True], res.stop_reason
    assert "no Python code block" in attempts[1].failure
    assert attempts[2].failure.startswith("check (smoke)")
    assert attempts[3].class_name == "AdaptiveSMC"
    # the second and third requests were repair prompts quoting the failure
    users = [r["body"]["messages"][1]["content"] for r in server.requests]
    assert users[0].startswith("The current best controller")
    assert "rejected before it could be tuned" in users[1] and "no Python code" in users[1]
    assert "rejected before it could be tuned" in users[2]
    # the prompts carry the case: equations, initial state, per-term J, waveform features;
    # the repair prompts the current best and the history, not only the failure
    system = server.requests[0]["body"]["messages"][0]["content"]
    assert "L di_L/dt = v_in - i_L (r_L + d r_on) - d2 (v_D + R (v_C + r_C i_L)" in system
    assert "Initial state: i_L = 0 A, v_C = 50 V" in system
    assert "J by term" in users[0] and "Waveform features:" in users[0]
    assert "nominal, startup at t = 0 s: overshoot" in users[0]
    assert "Your previous reply was rejected" in users[1]
    assert "For context, the design so far" in users[1] and "#0 SMC: J = " in users[1]
    assert "#1 (no class): rejected" in users[2] and "Your previous candidate (`" in users[2]
    events = [json.loads(x) for x in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    calls = [e for e in events if e["type"] == "llm_call"]
    assert len(calls) == 3 and all(c["prompt_tokens"] == 1200 for c in calls)
    assert res.usage["prompt_tokens"] == 3600


def test_resume_rebuilds_the_policy_with_the_runs_own_server(server, tmp_path):
    """`gencontrol design --resume RUN` of a language-model run rebuilds its policy with
    the server and the settings the run was made with (it went to the provider's public
    host before), and the run's config never holds the key."""
    import argparse

    from gencontrol_jax.cli import _policy, stored_llm
    from gencontrol_jax.search import RunStore

    server.queue += ["good"]
    plant, scenario, _ = gc.paper_case()
    policy = LLMPolicy(
        "openai/fake-model",
        api_base=server.url,
        api_key="test",
        n_candidates=1,
        temperature=0.3,
        cache_dir=tmp_path / "run" / "llm_cache",
    )
    settings = DesignSettings(
        population=8, generations=2, max_attempts=2, extra_rounds=0, verify=False, baselines=()
    )
    design(plant, scenario, run_dir=tmp_path / "run", policy=policy, settings=settings)
    stored = RunStore(tmp_path / "run").config
    assert "api_key" not in json.dumps(stored) and "test" not in stored["policy_settings"].values()
    args = argparse.Namespace(
        llm=None, api_base=None, candidates=None, out=None, resume=str(tmp_path / "run")
    )
    again = _policy(args, stored_llm(stored))
    assert isinstance(again, LLMPolicy)
    assert again.api_base == server.url and again.temperature == 0.3
    assert again.model == "openai/fake-model"
    args.api_base = "http://127.0.0.1:1/v1"  # a flag given at resume time still wins
    assert _policy(args, stored_llm(stored)).api_base == "http://127.0.0.1:1/v1"


def test_accounting_splits_calls_and_never_prices_the_unknown_at_zero():
    from gencontrol_jax.report.build import active_time
    from gencontrol_jax.search.llm import cost_text, usage_of

    tok = {"prompt_tokens": 10, "completion_tokens": 5}
    calls = [
        {"text": "a", "cost_usd": None, **tok},  # a local model: litellm has no price
        {"text": "b", "cost_usd": None, "cached": True, **tok},
        {"error": "Timeout", "cached": False},
    ]
    u = usage_of(calls)
    assert (u["calls"], u["fresh_calls"], u["cached_calls"], u["failed_calls"]) == (3, 1, 1, 1)
    assert u["prompt_tokens"] == 10 and u["unpriced_calls"] == 1
    assert cost_text(u) == "unknown (1 call at a price litellm does not know)"
    priced = usage_of([{"text": "c", "cost_usd": 0.002, **tok}, *calls])
    assert cost_text(priced) == "$0.0020 + 1 call at an unknown price"
    events = [
        {"type": "run_started", "time": 0.0},
        {"type": "round_done", "time": 10.0},
        {"type": "resumed", "time": 1000.0},  # the run sat idle for 990 s
        {"type": "finished", "time": 1005.0},
    ]
    assert active_time(events) == 15.0


def test_the_prompt_carries_the_physics_the_batch_and_the_checkers_rules():
    """The paper case with its batch (L, C +-30 %, V_in 40-60 V): the system prompt states
    the model equations with units, the batch's ranges, and the rules generated from the
    checker's own allow-list (so they cannot disagree)."""
    from gencontrol_jax.search.capabilities import rules_text

    plant, sc, _ = gc.paper_case()
    batch = Problem.build(
        *gc.uncertainty_batch(
            plant, sc, {"inductance": 0.3, "capacitance": 0.3, "input_voltage": (40, 60)}
        )
    )
    ctx = context_of(Problem.build(plant, sc), gc.nominal_values(plant, sc), gc.Objective(), batch)
    text = LLMPolicy("openai/x", api_key="test").system_prompt(ctx)
    assert "C dv_C/dt = i_D - (v_C + r_C i_D) / (R + r_C)" in text
    assert "v_out (V): output voltage" in text
    assert "inductance 0.0007 .. 0.0013 (nominal 0.001)" in text
    assert "input_voltage 40 .. 60 (nominal 50)" in text
    assert "9 members (member 0 the nominal plant)" in text
    assert rules_text() in text


def test_a_gain_at_its_bound_asks_to_widen_it_not_that_retuning_cannot_help(context):
    from gencontrol_jax.search.diagnosis import Diagnosis, Fact, Finding
    from gencontrol_jax.search.history import Attempt, Candidate

    def attempt(facts):
        d = Diagnosis(passed=False, nominal_passed=False, cost=2.0, specs={}, facts=facts)
        cand = Candidate(gc.template_source("smc"), "start", "start")
        return Attempt(0, 0, cand, "SMC", True, cost=2.0, gains={"kv": 10.0}, diagnosis=d)

    policy = LLMPolicy("openai/x", api_key="test")
    at_bound = Fact(Finding.GAIN_AT_BOUND, "tuned gains at a search bound: kv", 1.0)
    text = policy.user_prompt(History([attempt((at_bound,))]), context)
    assert "Widen that `Bound`" in text and "retuning alone will not fix" not in text
    plain = policy.user_prompt(History([attempt(())]), context)
    assert "retuning alone will not fix" in plain and "Widen that" not in plain
    # a rejected candidate: its class name in the history, its failing line quoted
    bad = Attempt(
        1,
        1,
        Candidate("import os\nclass Evil(AbstractController):\n    pass\n", "x", "llm", 0),
        failure="check (static): line 1: import of 'os' is not allowed",
    )
    repair = policy.user_prompt(History([attempt(()), bad]), context)
    assert "Failing line 1: `import os`" in repair and "#1 Evil: rejected" in repair


def test_the_pool_repairs_then_grows_several_branches_and_explores_when_stale(context):
    """A round's requests: a repair of each rejected candidate of the last round, a new
    structure once the best is stale, then modifications of the pool's branches (the
    best of each distinct structure) in turn."""
    from gencontrol_jax.search.diagnosis import Diagnosis
    from gencontrol_jax.search.history import Attempt, Candidate

    def tuned(i, rnd, name, cost, parent=None):
        d = Diagnosis(passed=True, nominal_passed=True, cost=cost, specs={})
        cand = Candidate(f"class {name}(AbstractController):\n    pass\n", "", "llm", parent)
        return Attempt(i, rnd, cand, name, True, cost=cost, gains={}, diagnosis=d)

    rejected = Attempt(4, 3, Candidate("", "x", "llm", 2), failure="reply: no code")
    attempts = [
        tuned(0, 0, "SMC", 10.0),
        tuned(1, 1, "SMCBoundaryLayer", 2.0, 0),
        tuned(2, 2, "AdaptiveSMC", 1.0, 1),
        tuned(3, 3, "SMCBoundaryLayer", 1.5, 1),
        rejected,
    ]
    history = History(attempts)
    assert [a.class_name for a in history.pool(3)] == ["AdaptiveSMC", "SMCBoundaryLayer", "SMC"]
    assert history.stale_rounds() == 1
    policy = LLMPolicy("openai/x", api_key="test", n_candidates=4, explore_after=2)
    plan = policy.plan(history)
    assert [(k, t.id if t else None) for k, t in plan] == [
        ("repair", 4),
        ("modify", 2),
        ("modify", 3),
        ("modify", 0),
    ]
    # two rounds without a better design: one request asks for a new structure
    history.attempts.append(tuned(5, 4, "SuperTwisting", 3.0, 2))
    assert history.stale_rounds() == 2
    kinds = [k for k, _ in policy.plan(history)]
    assert kinds == ["propose", "modify", "modify", "modify"]
    # not every stale round: the next one grows the pool again, the one after explores
    history.attempts.append(tuned(6, 5, "SuperTwisting", 3.1, 2))
    assert [k for k, _ in policy.plan(history)] == ["modify"] * 4
    history.attempts.append(tuned(7, 6, "SuperTwisting", 3.2, 2))
    assert policy.plan(history)[0][0] == "propose"
    fresh = policy.user_prompt(history, context, fresh=True)
    assert "have stalled" in fresh and "#2 AdaptiveSMC: J = 1" in fresh
    branch = policy.user_prompt(history, context, parent=attempts[3])
    assert "structure `SMCBoundaryLayer`, J = 1.5" in branch


def test_a_round_of_parallel_proposals_grows_a_tree(server, tmp_path):
    """Two candidates per round through the loopback server: both are tuned, each
    records the branch it modifies, and the second round repairs the broken one."""
    server.queue += ["good", "no_code", "fails_to_trace", "good"]
    plant, scenario, _ = gc.paper_case()
    policy = LLMPolicy(
        "openai/fake-model",
        api_base=server.url,
        api_key="test",
        cache_dir=tmp_path / "cache",
        n_candidates=2,
    )
    settings = DesignSettings(
        population=8, generations=3, max_attempts=5, extra_rounds=5, verify=False
    )
    res = design(plant, scenario, run_dir=tmp_path / "run", policy=policy, settings=settings)
    attempts = res.history.attempts
    assert [a.round for a in attempts] == [0, 1, 1, 2, 2]
    assert [a.candidate.move for a in attempts[1:]] == ["modify", "modify", "repair", "modify"]
    assert attempts[1].candidate.parent == 0 and attempts[2].candidate.parent == 0
    assert attempts[3].candidate.parent == 0  # the repair keeps the broken one's branch
    users = [r["body"]["messages"][1]["content"] for r in server.requests]
    assert "Your previous reply was rejected" in users[2]
    assert res.history.best.class_name == "AdaptiveSMC"


def test_the_prompt_shows_what_each_controller_costs_to_run(context):
    from gencontrol_jax.search.diagnosis import Diagnosis
    from gencontrol_jax.search.history import Attempt, Candidate

    d = Diagnosis(passed=True, nominal_passed=True, cost=1.2, specs={})
    cost = {"ops_per_step": 26, "state_size": 2}
    best = Attempt(
        0,
        0,
        Candidate(gc.template_source("adaptive_smc"), "start", "start"),
        "AdaptiveSMC",
        True,
        cost=1.2,
        gains={"kv": 1.0},
        diagnosis=d,
        summary={"controller_cost": cost},
    )
    text = LLMPolicy("openai/x", api_key="test").user_prompt(History([best]), context)
    assert "Controller cost: 26 operations per step, 2 state values" in text
    assert "#0 AdaptiveSMC: J = 1.2, spec met, 26 ops/step" in text


@pytest.mark.parametrize("vision", [True, False])
def test_a_vision_model_is_shown_the_waveforms(server, tmp_path, vision):
    """Through litellm to the loopback server with a model litellm knows takes images
    (gpt-4o): the modify prompt carries the current best's waveform figure (simulated in
    a worker, a PNG); with vision off, text only. The event log keeps the image's size,
    not its bytes."""
    import base64 as b64

    server.queue += ["good"]
    plant, scenario, _ = gc.paper_case(t_end=0.1)
    policy = LLMPolicy(
        "openai/gpt-4o",
        api_base=server.url,
        api_key="test",
        cache_dir=tmp_path / "cache",
        vision=vision,
    )
    settings = DesignSettings(population=8, generations=2, max_attempts=2, verify=False)
    design(plant, scenario, run_dir=tmp_path / "run", policy=policy, settings=settings)
    content = server.requests[0]["body"]["messages"][1]["content"]
    log = (tmp_path / "run" / "events.jsonl").read_text()
    if not vision:
        assert isinstance(content, str) and "image_url" not in log
        return
    text, image = content
    assert text["type"] == "text" and "attached figure" in text["text"]
    url = image["image_url"]["url"]
    assert url.startswith("data:image/png;base64,")
    assert b64.b64decode(url.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert "[PNG, " in log and url[22:200] not in log
