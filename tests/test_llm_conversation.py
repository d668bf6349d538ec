"""The recorded design conversation, replayed through the loopback server (issue 14).

Six replies written by a language model (Claude, in a development session) to the real
prompts of a pool-based design run on the paper case, recorded once
(``tests/llm_replies/conversation/README.md`` says how). Over three rounds of two requests
each, the model turns the standard SMC into a boundary-layer SMC, an energy-based
cascade, an adaptive-load SMC and finally a boundary-layer SMC with a load-current
observer. One reply breaks a rule of the checker and is repaired in the next round.

The replay runs at small settings that fit CI (population 16, generations 8, no
finalist verification). It checks the tree (which attempt each reply modified), the
lineage, the failed reply and the repair prompt that quotes its failure. It also checks
that the final design's J is below the J of the ``cascaded_pi`` template tuned in the
same run at the same settings. ``benchmarks/llm_conversation.py`` replays it at the main
job's settings.
"""

import json

import pytest
from llm_server import CONVERSATION, FakeOpenAI, recorded_conversation

from gencontrol_jax.config import load_config
from gencontrol_jax.search import DesignSettings, RunStore, design
from gencontrol_jax.search.llm import LLMPolicy


@pytest.mark.slow
def test_the_recorded_conversation_beats_the_tuned_template(tmp_path):
    conv = recorded_conversation()
    exchanges = conv["exchanges"]
    cfg = load_config(None)  # the paper case as `gencontrol design` runs it (batch included)
    server = FakeOpenAI()
    server.queue += [e["queue"] for e in exchanges]
    try:
        policy = LLMPolicy(
            "openai/claude-dev",
            api_base=server.url,
            api_key="test",
            cache_dir=tmp_path / "cache",
            **conv["policy"],
        )
        settings = DesignSettings(
            **{
                **cfg.design,
                "population": 16,
                "generations": 8,
                "verify": False,
                "baselines": ("cascaded_pi",),
            }
        )
        res = design(
            cfg.plant,
            cfg.scenario,
            run_dir=tmp_path / "run",
            policy=policy,
            batch=cfg.batch,
            objective=cfg.objective,
            settings=settings,
        )
    finally:
        server.close()
    attempts = res.history.attempts
    # every recorded reply was asked for, and nothing more: the run stops with the spec
    # met after the two extra rounds that follow the first design to meet it
    assert len(server.requests) == len(exchanges) == 6
    assert res.stop_reason == "spec met"
    # the tree: the two branches of round 1 both modify the SMC; round 2 modifies the
    # pool's two best structures (EnergyCascade first, then SMCBoundaryIntegral); round 3
    # repairs the rejected candidate on its branch and modifies the best (AdaptiveLoadSMC)
    assert [a.round for a in attempts] == [0, 1, 1, 2, 2, 3, 3]
    moves = [a.candidate.move for a in attempts]
    assert moves == ["start", "modify", "modify", "modify", "modify", "repair", "modify"]
    assert [a.candidate.parent for a in attempts[1:]] == [e["parent"] for e in exchanges]
    assert [a.class_name for a in attempts if a.ok] == [
        "SMC",
        "SMCBoundaryIntegral",
        "EnergyCascade",
        "AdaptiveLoadSMC",
        "EnergyObserverCascade",
        "LoadObserverSMC",
    ]
    users = [r["body"]["messages"][1]["content"] for r in server.requests]
    for text, e in zip(users, exchanges, strict=True):
        # each request asks what the model was asked (the numbers differ at these settings)
        head = e["prompt"].splitlines()[0].split(", J =")[0]
        assert text.splitlines()[0].split(", J =")[0] == head
        assert f"`{e['target_class']}`" in head
    # (the exact prompts are compared with the recorded ones at the recording's settings by
    # benchmarks/llm_conversation.py; here a change of prompt wording does not fail CI)
    # the one broken reply: rejected by the static check, before any tuning
    broken = attempts[3]
    assert not broken.ok and [a.ok for a in attempts].count(False) == 1
    assert broken.failure.startswith("check (static): line 77:")
    assert '"_energy" is an invalid variable name' in broken.failure
    # the repair prompt quotes the failure and the failing line, with the run's context
    repair = users[4]
    assert repair.startswith("Your previous candidate (`EnergyObserverCascade`) was rejected")
    assert f"Reason: {broken.failure}" in repair
    assert "Failing line 77: `def _energy(self, v, i_l):`" in repair
    assert "The current best controller is `AdaptiveLoadSMC`" in repair
    assert f"#3 EnergyObserverCascade: rejected ({broken.failure[:60]}" in repair
    assert attempts[5].ok and attempts[5].candidate.move == "repair"
    # the lineage of the final design, in the result and in the event log
    assert [a.id for a in res.lineage] == [0, 1, 4, 6]
    store = RunStore(tmp_path / "run")
    assert store.events("finished")[-1]["lineage"] == [0, 1, 4, 6]
    # the final J against the template tuned in the same run with the same budget
    (baseline,) = store.events("baseline")
    assert baseline["template"] == "cascaded_pi"
    assert res.best.id == 6 and res.best.round == 3
    assert res.best.cost < baseline["cost"], (res.best.cost, baseline["cost"])
    assert attempts[5].cost < baseline["cost"]  # the repaired design beats it too
    # accounting: six fresh calls with the recorded token counts
    tokens = [json.loads((CONVERSATION / f"{e['reply']}.json").read_text()) for e in exchanges]
    assert res.usage["fresh_calls"] == 6 and res.usage["failed_calls"] == 0
    assert res.usage["prompt_tokens"] == sum(t["prompt_tokens"] for t in tokens)
