"""The language-model policy, through litellm (any provider).

Prompts live only in ``prompts/`` (``system.md``, ``propose.md``, ``modify.md``,
``repair.md`` and ``guidance/*.md``), as ``string.Template`` files filled with the
plant, spec, template library, current structure and gains, diagnosis and history.
The reply's code is the fenced Python block that defines a class; a reply without
one becomes a candidate that fails with that reason (and a repair prompt next).

Provider errors are retried with exponential backoff; every request is cached on
disk, keyed on its content, so a resumed run replays the same replies; tokens and
cost are counted per call and per run.
"""

import base64
import hashlib
import json
import os
import re
import time
from pathlib import Path
from string import Template

from ..controllers import template_source
from .capabilities import rules_text
from .diagnosis import Finding
from .history import Attempt, Candidate, History
from .policies import AbstractPolicy, DesignContext


def _value_text(v) -> str:
    """A nominal value as the prompt shows it (numbers ``%g``, a topology by name)."""
    return f"{v:g}" if isinstance(v, int | float) else str(v)


def usage_of(calls: list[dict]) -> dict:
    """Accounting of LLM calls: fresh (answered by the provider), cached (replayed, no
    request) and failed calls counted apart; tokens and cost of the fresh ones; calls at
    a price litellm does not know are counted, not priced at zero."""
    fresh = [c for c in calls if not c.get("cached") and "text" in c]
    unknown = [c for c in fresh if c.get("cost_usd") is None]
    return {
        "calls": len(calls),
        "fresh_calls": len(fresh),
        "cached_calls": sum(bool(c.get("cached", False)) for c in calls),
        "failed_calls": sum("error" in c for c in calls),
        "prompt_tokens": sum(c["prompt_tokens"] for c in fresh),
        "completion_tokens": sum(c["completion_tokens"] for c in fresh),
        "cost_usd": sum(c["cost_usd"] for c in fresh if c.get("cost_usd") is not None),
        "unpriced_calls": len(unknown),
    }


def cost_text(usage: dict) -> str:
    """``$0.0123``, ``unknown (3 calls at a price litellm does not know)``, or both."""
    n = usage.get("unpriced_calls", 0)
    if n and usage["fresh_calls"] == n:
        return f"unknown ({n} call{'s' * (n > 1)} at a price litellm does not know)"
    text = f"${usage['cost_usd']:.4f}"
    return text + (f" + {n} call{'s' * (n > 1)} at an unknown price" if n else "")


def prompts_dir() -> Path:
    """Where the prompt texts are: ``GENCONTROL_PROMPTS`` if set; in a source checkout
    the top-level ``prompts/`` (the files you edit); in an installed package the same
    files as package data (``gencontrol_jax.prompts``)."""
    env = os.environ.get("GENCONTROL_PROMPTS")
    if env:
        return Path(env)
    checkout = Path(__file__).parents[2] / "prompts"
    if (checkout / "system.md").is_file():
        return checkout
    import importlib.util

    spec = importlib.util.find_spec("gencontrol_jax.prompts")  # package data, no code
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError(
            "gencontrol_jax: the prompt texts are missing (neither a checkout's prompts/ nor "
            "the installed gencontrol_jax/prompts); set GENCONTROL_PROMPTS to their folder"
        )
    return Path(next(iter(spec.submodule_search_locations)))


PROMPTS = prompts_dir()
GUIDANCE = {  # diagnosis finding -> guidance snippet in prompts/guidance/
    Finding.STEADY_STATE_ERROR: "steady_state_error",
    Finding.CHATTERING: "chattering",
    Finding.OVERSHOOT: "overshoot",
    Finding.UNDERSHOOT: "overshoot",
    Finding.DISTURBANCE_PEAK: "overshoot",
    Finding.SLOW_SETTLING: "slow_response",
    Finding.SLOW_RECOVERY: "slow_response",
    Finding.SATURATED: "slow_response",
    Finding.MISMATCH_SENSITIVE: "mismatch",
    Finding.UNSTABLE: "unstable",
    Finding.FAILS_SWITCHED_MODEL: "verification",
    Finding.FAILS_REFERENCE_SOLVER: "verification",
    Finding.SOLVER_MISMATCH: "verification",
    Finding.GAIN_AT_BOUND: "gain_at_bound",
    Finding.TOO_COSTLY: "too_costly",
}
_FENCE = re.compile(r"```(?:python|py)?[ \t]*\n(.*?)```", re.DOTALL)


def prompt(name: str, **fields) -> str:
    """Fill ``prompts/<name>.md`` (``$field`` placeholders)."""
    path = PROMPTS / f"{name}.md"
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"prompt template {path} is missing") from None
    return Template(text).substitute(**fields)


def extract_code(reply: str) -> str | None:
    """The fenced Python block defining a class (the last such block), else ``None``."""
    blocks = [b.strip() for b in _FENCE.findall(reply or "")]
    with_class = [b for b in blocks if re.search(r"^class \w+", b, re.MULTILINE)]
    return with_class[-1] + "\n" if with_class else None


def _litellm():
    os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
    try:
        import litellm
    except ImportError:
        raise ImportError(
            "the LLM policy needs litellm: pip install 'gencontrol_jax[llm]'"
        ) from None
    litellm.suppress_debug_info = True
    return litellm


class LLMPolicy(AbstractPolicy):
    """Proposals from a language model through ``litellm.completion``.

    **Arguments:**

    - ``model``: a litellm model string, e.g. ``"openai/gpt-4o"``,
      ``"anthropic/claude-sonnet-4-5"``, ``"ollama/qwen2.5-coder"``; with ``api_base`` any
      OpenAI-compatible server (``"openai/<name>"`` + ``api_base="http://host:port/v1"``).
    - ``n_candidates``: candidates requested per round (one call each).
    - ``timeout``, ``max_retries``, ``backoff``: per-call timeout (s), retries on provider
      errors, first backoff delay (s, doubled each retry).
    - ``cache_dir``: request cache folder (``None``: no cache).
    - ``mock_response``: passed to litellm (offline tests and demos).
    - ``api_key``: optional; otherwise the provider's usual environment variable.
    """

    def __init__(
        self,
        model: str,
        *,
        api_base: str | None = None,
        api_key: str | None = None,
        n_candidates: int = 1,
        temperature: float = 0.7,
        timeout: float = 120.0,
        max_retries: int = 3,
        backoff: float = 2.0,
        cache_dir: Path | str | None = None,
        mock_response=None,
        max_history: int = 8,
        pool_size: int = 3,
        explore_after: int = 2,
        vision: bool = True,
        on_call=None,
    ):
        if not model or ("/" not in model and not model.startswith(("gpt", "claude"))):
            raise ValueError(
                f"LLMPolicy: model {model!r} is not a litellm model string like "
                "'openai/gpt-4o' or 'ollama/llama3'"
            )
        if n_candidates < 1 or max_retries < 0 or timeout <= 0:
            raise ValueError("LLMPolicy: n_candidates >= 1, max_retries >= 0, timeout > 0")
        if pool_size < 1 or explore_after < 1:
            raise ValueError("LLMPolicy: pool_size >= 1 and explore_after >= 1")
        self.pool_size, self.explore_after = pool_size, explore_after
        self.vision = vision
        # set by the design loop: the PNG of an attempt's nominal waveforms (from a worker)
        self.figure_of = None
        self.model, self.api_base, self.api_key = model, api_base, api_key
        self.n_candidates, self.temperature, self.timeout = n_candidates, temperature, timeout
        self.max_retries, self.backoff = max_retries, backoff
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self.mock_response, self.max_history, self.on_call = mock_response, max_history, on_call
        self.name = f"llm:{model}"
        self.calls: list[dict] = []

    def settings(self) -> dict:
        """Model, server and request settings (never the API key): a resumed run makes
        the same requests, so its cache replays them."""
        return {
            "model": self.model,
            "api_base": self.api_base,
            "n_candidates": self.n_candidates,
            "temperature": self.temperature,
            "timeout": self.timeout,
            "max_retries": self.max_retries,
            "backoff": self.backoff,
            "max_history": self.max_history,
            "pool_size": self.pool_size,
            "explore_after": self.explore_after,
            "vision": self.vision,
        }

    # -- prompts -------------------------------------------------------------------
    def system_prompt(self, ctx: DesignContext) -> str:
        nominal = ", ".join(f"{k} = {_value_text(v)}" for k, v in ctx.nominal.items())
        return prompt(
            "system",
            plant=ctx.plant_description,
            measurements=", ".join(ctx.measurements),
            input_name=ctx.input_name,
            input_min=f"{ctx.input_bounds[0]:g}",
            input_max=f"{ctx.input_bounds[1]:g}",
            control_period=f"{ctx.control_period:g}",
            scenario=ctx.scenario_description,
            physics=ctx.physics or "(no model equations documented for this plant)",
            initial=ctx.initial or "the plant's rest state",
            batch=ctx.batch or "none (the nominal plant only)",
            nominal=nominal,
            spec=ctx.spec_text,
            rules=rules_text(),
        )

    def _history_rows(self, history: History) -> str:
        rows = [
            f"- #{a.id} {a.class_name or _class_of(a.candidate.source)}: "
            + (
                f"J = {a.cost:.4g}, spec {'met' if a.diagnosis.passed else 'not met'}"
                + _cost_text(a, short=True)
                if a.ok
                else f"rejected ({a.failure[:120]})"
            )
            for a in history.attempts[-self.max_history :]
        ]
        return "\n".join(rows) or "- (none yet)"

    def user_prompt(
        self,
        history: History,
        ctx: DesignContext,
        *,
        parent: Attempt | None = None,
        repair: Attempt | None = None,
        fresh: bool = False,
    ) -> str:
        """The user message: a repair of ``repair`` (default: the last attempt if it was
        rejected), a new structure (``fresh``, or nothing tuned yet), or a modification of
        ``parent`` (default: the best attempt)."""
        last = repair
        if last is None and parent is None and not fresh:
            last = history.last
        best = history.best
        if last is not None and not last.ok:
            source = last.candidate.source.strip()
            if best is not None:
                context = (
                    f"The current best controller is `{best.class_name}` (J = {best.cost:.4g}); "
                    f"its performance:\n{best.diagnosis.to_text()}"
                )
            else:
                context = "No candidate has been tuned yet."
            name = last.class_name or _class_of(source)
            return prompt(
                "repair",
                what=(f"Your previous candidate (`{name}`)" if source else "Your previous reply"),
                reason=last.failure,
                failing_line=_failing_line(last.failure, source),
                source_block=f"```python\n{source}\n```\n" if source else "",
                best=context,
                history=self._history_rows(history),
            )
        if best is None or fresh:
            n = ctx.nominal
            library = "\n".join(
                f"- {name}: {_first_line(template_source(name))}" for name in ctx.templates
            )
            tried = ""
            if best is not None:
                tried = (
                    "The structures tried so far have stalled (best first); propose a "
                    "structure different from all of them:\n" + self._history_rows(history)
                )
            return prompt(
                "propose",
                device=ctx.plant_class,
                library=library,
                objective=ctx.spec_text,
                components=", ".join(
                    f"{k} = {_value_text(n[k])}"
                    for k in n
                    if k not in ("reference", "control_period")
                ),
                operating=f"reference = {n.get('reference', 0):g}",
                tried=tried,
            )
        best = parent or best
        d = best.diagnosis
        guidance = "\n\n".join(
            dict.fromkeys(
                prompt(f"guidance/{GUIDANCE[f.name]}") for f in d.facts if f.name in GUIDANCE
            )
        )
        gains = ", ".join(f"{k} = {v}" for k, v in best.gains.items()) + _cost_text(best)
        closing = prompt(
            "closing_at_bound" if d.has(Finding.GAIN_AT_BOUND) else "closing_retune"
        ).strip()
        return prompt(
            "modify",
            class_name=best.class_name,
            cost=f"{best.cost:.4g}",
            source=best.candidate.source.strip(),
            gains=gains,
            diagnosis=d.to_text(),
            guidance=guidance or "",
            history=self._history_rows(history),
            closing=closing,
        )

    # -- calls ---------------------------------------------------------------------
    def plan(self, history: History) -> list[tuple[str, Attempt | None]]:
        """What each of this round's ``n_candidates`` requests asks for: first a repair of
        each candidate the last round had rejected, then, once the best has not improved
        for ``explore_after`` rounds, one new structure, and the rest modifications of the
        pool's branches in turn (the best of each of the ``pool_size`` best structures)."""
        n = self.n_candidates
        last = history.last
        last_round = [a for a in history.attempts if last is not None and a.round == last.round]
        plans: list[tuple[str, Attempt | None]] = [("repair", a) for a in last_round if not a.ok][
            :n
        ]
        pool = history.pool(self.pool_size)
        if not pool:
            return plans + [("propose", None)] * (n - len(plans))
        stale = history.stale_rounds()
        # every explore_after-th stale round asks for a new structure (not every round:
        # with one request per round the pool would never be grown again)
        if len(plans) < n and stale >= self.explore_after and stale % self.explore_after == 0:
            plans.append(("propose", None))
        i = 0
        while len(plans) < n:
            plans.append(("modify", pool[i % len(pool)]))
            i += 1
        return plans

    def propose(self, history: History, context: DesignContext) -> list[Candidate]:
        system = {"role": "system", "content": self.system_prompt(context)}
        out = []
        for i, (kind, target) in enumerate(self.plan(history)):
            if kind == "repair":
                text = self.user_prompt(history, context, repair=target)
                parent = target.candidate.parent
            elif kind == "propose":
                text = self.user_prompt(history, context, fresh=True)
                parent = None
            else:
                text = self.user_prompt(history, context, parent=target)
                parent = target.id
            content = text
            image = self._figure(target) if kind == "modify" else None
            if image is not None:
                content = [
                    {"type": "text", "text": text + "\n\n" + prompt("figure").strip()},
                    {
                        "type": "image_url",
                        "image_url": {"url": "data:image/png;base64," + image},
                    },
                ]
            reply = self.complete([system, {"role": "user", "content": content}], index=i)
            code = extract_code(reply["text"])
            rationale = _explanation(reply["text"]) or "(no explanation)"
            move = {"repair": "repair", "propose": "new structure"}.get(kind, "modify")
            if code is None:
                out.append(
                    Candidate(
                        "",
                        rationale,
                        self.name,
                        parent,
                        move,
                        reply_error="the reply contained no Python code block defining a class",
                    )
                )
            else:
                out.append(Candidate(code, rationale, self.name, parent, move))
        return out

    def complete(self, messages: list[dict], *, index: int = 0) -> dict:
        request = {
            "model": self.model,
            "messages": messages,
            "temperature": self.temperature,
            "index": index,
            "api_base": self.api_base,
        }
        key = hashlib.sha256(json.dumps(request, sort_keys=True).encode()).hexdigest()
        cached = self._cache_get(key)
        if cached is not None:
            record = {**cached, "cached": True, "key": key}
            self._record(record)
            return record
        litellm = _litellm()
        delay, attempt = self.backoff, 0
        while True:
            t0 = time.perf_counter()
            try:
                # max_retries / num_retries = 0: neither the provider SDK nor litellm may
                # retry behind this backoff loop (it owns the retries and counts them)
                kwargs = dict(
                    model=self.model,
                    messages=messages,
                    temperature=self.temperature,
                    timeout=self.timeout,
                    api_base=self.api_base,
                    api_key=self.api_key,
                    max_retries=0,
                    num_retries=0,
                )
                if self.mock_response is not None:
                    kwargs["mock_response"] = self.mock_response
                resp = litellm.completion(**{k: v for k, v in kwargs.items() if v is not None})
                break
            except Exception as e:  # provider errors: retry with backoff
                if attempt >= self.max_retries or not _retryable(e, litellm):
                    self._record(
                        {
                            "key": key,
                            "error": f"{type(e).__name__}: {e}"[:500],
                            "retries": attempt,
                            "cached": False,
                        }
                    )
                    raise LLMError(
                        f"{self.model}: {type(e).__name__}: "
                        f"{str(e).splitlines()[0] if str(e) else ''}"
                    ) from e
                attempt += 1
                time.sleep(delay)
                delay *= 2
        text = resp.choices[0].message.content or ""
        usage = getattr(resp, "usage", None)
        prompt_tokens = int(getattr(usage, "prompt_tokens", 0) or 0)
        completion_tokens = int(getattr(usage, "completion_tokens", 0) or 0)
        try:
            cost = float(litellm.completion_cost(completion_response=resp))
        except Exception:  # the provider's price is unknown to litellm (local model, mock)
            cost = None
        record = {
            "key": key,
            "text": text,
            "prompt_tokens": prompt_tokens,
            "completion_tokens": completion_tokens,
            "cost_usd": cost,
            "latency_s": time.perf_counter() - t0,
            "retries": attempt,
            "cached": False,
            "messages": messages,
        }
        self._cache_put(key, record)
        self._record(record)
        return record

    def sees_images(self) -> bool:
        """Vision on, a figure source set, and a model litellm knows to take images."""
        if not (self.vision and self.figure_of is not None):
            return False
        try:
            return bool(_litellm().supports_vision(model=self.model))
        except Exception:  # a model litellm does not know: text only
            return False

    def _figure(self, attempt: Attempt | None) -> str | None:
        """The base64 PNG of ``attempt``'s waveforms when the model takes images."""
        if attempt is None or not self.sees_images():
            return None
        try:
            png = self.figure_of(attempt)
        except Exception:  # no figure (a worker failure): the text prompt still goes
            return None
        return base64.b64encode(png).decode() if png else None

    def _record(self, record: dict) -> None:
        self.calls.append(record)
        if self.on_call is not None:
            self.on_call({**record, "messages": _loggable(record.get("messages"))})

    def usage(self) -> dict:
        return usage_of(self.calls)

    def _cache_get(self, key):
        if self.cache_dir is None:
            return None
        path = self.cache_dir / f"{key}.json"
        if path.exists():
            try:
                return json.loads(path.read_text())
            except json.JSONDecodeError:
                return None
        return None

    def _cache_put(self, key, record):
        if self.cache_dir is None:
            return
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = self.cache_dir / f"{key}.json.tmp"
        tmp.write_text(json.dumps(record))
        tmp.replace(self.cache_dir / f"{key}.json")


class LLMError(RuntimeError):
    """A provider call failed after all retries."""


def _retryable(e: Exception, litellm) -> bool:
    names = (
        "RateLimitError",
        "APIConnectionError",
        "Timeout",
        "ServiceUnavailableError",
        "InternalServerError",
        "APIError",
        "BadGatewayError",
    )
    types = tuple(t for t in (getattr(litellm, n, None) for n in names) if isinstance(t, type))
    if isinstance(e, types):
        return not isinstance(e, getattr(litellm, "AuthenticationError", ())) and not isinstance(
            e, getattr(litellm, "BadRequestError", ())
        )
    return isinstance(e, TimeoutError | ConnectionError)


def _loggable(messages):
    """Messages for the event log: an attached image as its size, not its bytes (the
    request cache keeps the whole request)."""
    if not messages:
        return messages
    out = []
    for m in messages:
        content = m.get("content")
        if isinstance(content, list):
            content = [
                {"type": "image_url", "image_url": f"[PNG, {len(p['image_url']['url'])} chars]"}
                if p.get("type") == "image_url"
                else p
                for p in content
            ]
        out.append({**m, "content": content})
    return out


def _cost_text(a: Attempt, short: bool = False) -> str:
    """What the controller costs to run (operations per step, state values), if known:
    of two equally good structures the cheaper one deploys more easily."""
    c = (a.summary or {}).get("controller_cost") or {}
    if "ops_per_step" not in c or "state_size" not in c:
        return ""
    if short:
        return f", {c['ops_per_step']} ops/step"
    return (
        f"\nController cost: {c['ops_per_step']} operations per step, {c['state_size']} "
        "state values (of two equally good structures, prefer the cheaper one)"
    )


def _class_of(source: str) -> str:
    """The class a candidate's source defines (for a candidate rejected before loading)."""
    m = re.search(r"^class\s+([A-Za-z]\w*)", source or "", re.MULTILINE)
    return m.group(1) if m else "(no class)"


def _failing_line(failure: str, source: str) -> str:
    """``Failing line N: <text>`` when the failure names a line of the source."""
    m = re.search(r"\bline (\d+)", failure or "")
    lines = (source or "").splitlines()
    if not m or not 1 <= int(m.group(1)) <= len(lines):
        return ""
    n = int(m.group(1))
    return f"Failing line {n}: `{lines[n - 1].strip()}`\n"


def _first_line(source: str) -> str:
    import ast

    doc = ast.get_docstring(ast.parse(source)) or ""
    return doc.strip().splitlines()[0] if doc.strip() else ""


def _explanation(reply: str) -> str:
    text = _FENCE.sub("", reply or "").strip()
    return " ".join(text.split())[:600]
