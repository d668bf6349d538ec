"""Build ``report.md`` and a self-contained ``report.html`` from a run folder.

Contents: the convergence of J over design attempts (the paper's figure), output
voltage / inductor current / duty waveforms of the initial and the final controller
through start-up and the load steps, the final controller's envelope over the
uncertainty batch, the spec compliance table (nominal, batch, switched-model and
reference-solver verification), the structure lineage with the reason for every
step, the final controller's source and gains, and the policy, tokens, cost and wall
time. Regenerate it from a run folder at any time: ``gencontrol report RUN``.
"""

import base64
import html
import io
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import LogFormatter, MaxNLocator

from ..search.history import Attempt, rank
from ..search.llm import cost_text, usage_of
from ..search.store import RunStore
from ..search.worker import WAVEFORM_KEYS, WorkerPool


def _spec(attempt: Attempt) -> dict:
    """How a worker rebuilds an attempt's controller: its source and tuned gains."""
    return attempt.controller_spec()


def _array(b64: str) -> np.ndarray:
    """A numpy array a worker sent (``.npy`` bytes, never a pickle)."""
    return np.load(io.BytesIO(base64.b64decode(b64)), allow_pickle=False)


class _PlainLog(LogFormatter):
    """A log axis's tick labels as plain numbers (0.3, 2, 10, 0.0012: no mathtext), on
    the ticks matplotlib's own log formatter labels."""

    def __call__(self, x, pos=None):
        return f"{x:g}" if super().__call__(x, pos) else ""


def _left_margin(axes) -> float:
    """A left margin (inches) that holds the widest y tick label of ``axes`` and the
    axis label beside it, estimated from the labels' text (no layout pass): ~0.075 in
    per character of a 10-pt label."""
    widest = 0
    for ax in np.atleast_1d(axes).ravel():
        axis = ax.yaxis
        labels = axis.get_major_formatter().format_ticks(axis.get_majorticklocs())
        widest = max([widest, *(len(t) for t in labels)])
    return max(0.85, 0.45 + 0.075 * widest)


def _margins(fig, left=0.85, right=0.2, bottom=0.55, top=0.4, wspace=None, hspace=None):
    """Fixed margins around the axes, in inches (they hold the tick labels, the axis
    labels and a title; :func:`_left_margin` for tick labels of any width). A layout
    found from the contents (a tight bounding box, a constrained layout) lays the whole
    figure out once more before it is drawn: that took as long again as the drawing."""
    w, h = fig.get_size_inches()
    fig.subplots_adjust(
        left=left / w,
        right=1 - right / w,
        bottom=bottom / h,
        top=1 - top / h,
        wspace=wspace,
        hspace=hspace,
    )


def _png(fig) -> bytes:
    """The figure as PNG bytes, at its own size (its margins are fixed: :func:`_margins`)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def _convergence(attempts: list[Attempt]) -> bytes:
    fig, ax = plt.subplots(figsize=(7, 3.6))
    ok = [a for a in attempts if a.ok]
    ids = [a.id for a in ok]
    costs = [a.cost for a in ok]
    best = np.minimum.accumulate(costs) if costs else []
    ax.semilogy(ids, costs, "o", color="0.6", label="J of each tuned attempt")
    ax.semilogy(ids, best, "-", color="C0", lw=2, label="best J so far")
    first, last = min(ids, default=0), max(ids, default=0)
    for a in ok:
        # right of its point, but left of those near the right edge (inside the axes)
        left = len(ids) > 1 and a.id >= last - 0.15 * (last - first)
        ax.annotate(
            a.class_name,
            (a.id, a.cost),
            textcoords="offset points",
            xytext=(-4, 4) if left else (4, 4),
            ha="right" if left else "left",
            fontsize=7,
        )
    for a in attempts:
        if not a.ok:
            ax.axvline(a.id, color="C3", alpha=0.3, lw=1)
    ax.set_xlabel("design attempt")
    ax.set_ylabel("J (lower is better)")
    ax.set_title("Convergence of the objective over design iterations")
    ax.grid(True, which="both", alpha=0.3)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # attempts are numbered
    # J's ticks as plain numbers (0.5, 2, 10), the decades' and the minor ones alike
    ax.yaxis.set_major_formatter(_PlainLog())
    ax.yaxis.set_minor_formatter(_PlainLog(labelOnlyBase=False, minor_thresholds=(2, 0.4)))
    ax.legend(fontsize=8)
    _margins(fig, left=_left_margin(ax))
    return _png(fig)


LABELS = {
    "output_voltage": "output voltage (V)",
    "speed": "speed (rad/s)",
    "output": "output y",
    "duty": "duty",
    "armature_voltage": "armature voltage (V)",
    "i_q_reference": "i_q* (A)",
    "input": "input u",
}


def _labels(plant) -> tuple[str, str, str]:
    """Axis labels (output, current, input) for a plant's waveforms."""
    out = LABELS.get(plant.output_name, plant.output_name.replace("_", " "))
    inp = LABELS.get(plant.input_name, plant.input_name.replace("_", " "))
    return out, getattr(plant, "current_label", "current"), inp


def _waveform_column(axes, plant, waveforms: dict) -> None:
    for (label, w), color in zip(waveforms.items(), ("C3", "C0")):
        t = _array(w["time"])
        axes[0].plot(t, _array(w["output"]), color=color, lw=1, label=label)
        axes[1].plot(t, _array(w["current"]), color=color, lw=1, label=label)
        axes[2].plot(t, _array(w["input"]), color=color, lw=0.6, label=label)
    axes[0].plot(t, _array(w["reference"]), "k--", lw=0.8, label="reference")
    for ax, label in zip(axes, _labels(plant)):
        ax.set_ylabel(label)
    axes[2].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)


def _waveforms(
    plant,
    waveforms: dict,
    ideal: dict | None = None,
    effects: str = "",
    title: str = "Start-up and load steps: initial vs final controller (nominal)",
) -> bytes:
    """Initial vs final controller on the nominal case; with implementation effects the
    ideal loop (left) and the loop as implemented (right) side by side."""
    if ideal is None:
        fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
        _waveform_column(axes, plant, waveforms)
        axes[0].set_title(title)
        _margins(fig, left=_left_margin(axes), hspace=0.12)
        return _png(fig)
    fig, axes = plt.subplots(3, 2, figsize=(14, 7), sharex=True, sharey="row")
    _waveform_column(axes[:, 0], plant, ideal)
    _waveform_column(axes[:, 1], plant, waveforms)
    axes[0, 0].set_title("Nominal case, ideal loop")
    axes[0, 1].set_title("Nominal case, as implemented")
    fig.suptitle(f"as implemented: {effects}", fontsize=9)
    _margins(fig, left=_left_margin(axes[:, 0]), top=0.6, wspace=0.06, hspace=0.12)
    return _png(fig)


def _loop_rows(loops: list[dict], spec) -> tuple[list[str], list[list[str]]]:
    """The final controller on the implemented and the ideal loop, side by side."""
    from ..verdict import format_value

    refs = list(spec.limits())
    head = ["loop", "case", "J", "spec", *(spec.describe(r.key) for r in refs)]
    rows = []
    for row in loops:
        for case in ("nominal", "batch"):
            r = row.get(case)
            if r is None:
                continue
            cells = [row["loop"], case, f"{r['J']:.4g}", "met" if r["passed"] else "not met"]
            for ref in refs:
                v = r["summary"].get(ref.key)
                cells.append(
                    "n/a" if v is None else format_value(v, ref.info.unit, ref.info.fraction)
                )
            rows.append(cells)
    return head, rows


def _envelope(plant, env: dict, reference) -> bytes:
    t, y = _array(env["time"]), _array(env["output"])
    fig, ax = plt.subplots(figsize=(8, 3.4))
    ax.fill_between(
        t,
        y.min(axis=0),
        y.max(axis=0),
        color="C0",
        alpha=0.3,
        label=f"envelope over {y.shape[0]} batch members",
    )
    ax.plot(t, y[0], color="C0", lw=1, label="nominal")
    ax.plot(t, reference, "k--", lw=0.8, label="reference")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(_labels(plant)[0])
    ax.set_title("Final controller over the uncertainty batch")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    _margins(fig, left=_left_margin(ax))
    return _png(fig)


def _ran_on_text(events: list[dict]) -> str:
    """Where a cluster ran the worker tasks, with each node's isolation as it ran."""
    ran = [e for e in events if e["type"] == "ran_on"]
    if not ran:
        return ""
    counts: dict[tuple, int] = {}
    for e in ran:
        key = (e.get("host", "?"), e.get("isolation", "?"))
        counts[key] = counts.get(key, 0) + 1
    return "; as run: " + ", ".join(
        f"{n} task(s) on {host} ({level})" for (host, level), n in sorted(counts.items())
    )


def _transfer_text(data: dict | None) -> str | None:
    """The transfer functions a worker computed, printed here from their numbers."""
    from ..lti.export import TransferFunctions

    if not data:
        return None
    if "error" in data:
        return str(data["error"])

    def pair(key):
        num, den = data[key]
        return np.asarray(num, float), np.asarray(den, float)

    return TransferFunctions.of(pair("C"), pair("F"), float(data["dt"])).text()


def _linear(data: dict | None):
    """Bode + Nyquist PNG and the figures of the final loop (computed in a worker), or a
    one-line reason."""
    from ..analysis.linear import LoopAnalysis
    from .plots import plot_bode, plot_nyquist

    if not data or "error" in data:
        return None, None, (data or {}).get("error", "linear analysis unavailable")
    loop = _array(data["loop_gain"])
    closed = _array(data["closed_loop"])
    poles = np.array([complex(re, im) for re, im in data["poles_z"]])
    a = LoopAnalysis(
        dt=data["dt"],
        poles_z=poles,
        poles_s=np.log(poles.astype(complex) + 0j) / data["dt"] if poles.size else poles,
        stable=bool(data["stable"]),
        phase_margin=data["phase_margin"],
        gain_margin_db=data["gain_margin_db"],
        gain_crossover=data["gain_crossover"],
        phase_crossover=data["phase_crossover"],
        sensitivity_peak=data["sensitivity_peak"],
        bandwidth=data["bandwidth"],
        frequencies=_array(data["frequencies"]),
        loop_gain=loop[0] + 1j * loop[1],
        closed_loop=closed[0] + 1j * closed[1],
        measurement_names=tuple(data["measurement_names"]),
        set_aside=tuple(data["set_aside"]),
    )
    fig = plt.figure(figsize=(10, 4.2))
    # the Nyquist plot is square (equal axes): its column as wide as the figure is tall
    grid = fig.add_gridspec(2, 2, width_ratios=(1.75, 1))
    ax_mag = fig.add_subplot(grid[0, 0])
    ax_ph = fig.add_subplot(grid[1, 0], sharex=ax_mag)
    ax_ny = fig.add_subplot(grid[:, 1])
    plot_bode(a, ax=[ax_mag, ax_ph])
    plot_nyquist(a, ax=ax_ny)
    ax_mag.tick_params(labelbottom=False)  # the phase plot below shares its frequencies
    _margins(fig, wspace=0.2, hspace=0.08)
    rows = [
        ["phase margin", f"{a.phase_margin:.2f} deg at {a.gain_crossover:.4g} rad/s"],
        ["gain margin", f"{a.gain_margin_db:.2f} dB at {a.phase_crossover:.4g} rad/s"],
        ["sensitivity peak Ms", f"{a.sensitivity_peak:.3f}"],
        ["closed-loop bandwidth (-3 dB)", f"{a.bandwidth:.4g} rad/s"],
        ["slowest pole (continuous equivalent)", f"Re s = {data['max_pole_real']:.4g} 1/s"],
        ["linearised loop stable", a.stability_text],
        ["measurements in the loop", ", ".join(a.measurement_names)],
    ]
    return _png(fig), rows, None


def _spec_rows(best: Attempt, spec) -> tuple[list[str], list[list[str]]]:
    """One row per limit, one column per check of the verdict (value and pass/FAIL)."""
    from ..verdict import format_value

    checks = [c for c in best.diagnosis.verdict.checks if c.summary is not None]
    head = ["limit", *(c.kind.text.removeprefix("the ") for c in checks)]
    rows = []
    for ref in spec.limits():
        cells = [spec.describe(ref.key)]
        for c in checks:
            v = c.summary.get(ref.key)
            if v is None:
                cells.append("n/a")
                continue
            lim = ref.limit.host_value
            ok = v < lim if ref.info.upper else v > lim
            text = format_value(v, ref.info.unit, ref.info.fraction)
            cells.append(f"{text} {'pass' if ok else 'FAIL'}")
        rows.append(cells)
    stable = ["closed loop stable"]
    for c in checks:
        diverged = c.summary.get("diverged", False)
        stable.append("FAIL (diverged)" if diverged else "pass")
    rows.append(stable)
    return head, rows


def _check_rows(best: Attempt) -> list[list[str]]:
    return [
        [
            c.kind.text.removeprefix("the "),
            "pass" if c.passed else "FAIL",
            f"{c.cost:.4g}" if c.cost is not None else "-",
            c.describe(),
        ]
        for c in best.diagnosis.verdict.checks
    ]


def _term_rows(best: Attempt) -> list[list[str]]:
    rows = sorted(best.diagnosis.terms, key=lambda r: -abs(r["contribution"]))
    return [
        [
            r["term"],
            f"{r['weight']:g}",
            f"{r['normalised']:.4g} {r.get('scale', '')}".strip(),
            f"{r['contribution']:.4g}",
            f"{100 * r['share']:.1f} %",
        ]
        for r in rows
    ]


def _comparison_rows(best: Attempt, baselines: list[dict]) -> list[list[str]]:
    rows = [
        [
            f"designed: {best.class_name}",
            f"{best.cost:.4g}",
            "met (all checks)" if best.diagnosis.passed else "not met",
            _pair(best.summary, "overshoot"),
            _pair(best.summary, "steady_state_error"),
        ]
    ]
    for b in baselines:
        rows.append(
            [
                f"template: {b['template']}",
                f"{b['cost']:.4g}",
                "met on the averaged model (not verified)" if b["passed"] else "not met",
                _pair(b, "overshoot"),
                _pair(b, "steady_state_error"),
            ]
        )
    return rows


def _pair(summary: dict, key: str) -> str:
    nom = summary.get("nominal") or {}
    bat = summary.get("batch") or {}
    return f"{nom.get(key, float('nan')):.2%} / " + (f"{bat[key]:.2%}" if key in bat else "-")


def _md_table(head, rows) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(str(c).replace("|", "/") for c in r) + " |" for r in rows]
    return "\n".join(out)


def active_time(events: list[dict]) -> float:
    """Wall time the run was working: the sum of its segments (a resume starts a new
    one), without the idle time between an interrupted run and its resume."""
    total, start, last = 0.0, events[0]["time"], events[0]["time"]
    for e in events[1:]:
        if e["type"] in ("resumed", "resumed_finished_run"):
            total += last - start
            start = e["time"]
        last = e["time"]
    return total + (last - start)


def build_report(run_dir: Path | str) -> dict:
    """Write ``report.md``, ``report.html`` and the PNGs into ``RUN/report/``."""
    store = RunStore(run_dir)
    config = store.config
    events = store.events()
    attempts = store.attempts()  # finalist checks run after the rounds folded in
    if not any(a.ok for a in attempts):
        raise ValueError(f"{run_dir}: no tuned attempt to report on yet")
    problems = store.problem()
    nominal_problem = problems["nominal"]
    nominal = config["nominal"]
    best = min((a for a in attempts if a.ok), key=rank)
    first = next(a for a in attempts if a.ok)
    finished = next((e for e in reversed(events) if e["type"] == "finished"), None)
    verification = (finished or {}).get("verification", {})
    out = Path(run_dir) / "report"
    out.mkdir(exist_ok=True)
    plant = nominal_problem.plants
    effects = nominal_problem.implementation
    effects_text = effects.describe() if effects is not None else ""
    waves: dict = {}

    def draw_waveforms(event: dict) -> None:
        """The recorded runs' figures, drawn as soon as the worker sends the runs (it
        goes on with the linear analysis meanwhile)."""
        if event.get("type") != "report_waveforms" or waves:
            return
        waves.update({k: event.get(k) for k in WAVEFORM_KEYS})
        images["waveforms.png"] = _waveforms(
            plant, waves["waveforms"], waves["ideal_waveforms"], effects_text
        )
        if waves["envelope"] is not None:
            ref = _array(next(iter(waves["waveforms"].values()))["reference"])
            images["envelope.png"] = _envelope(plant, waves["envelope"], ref)

    def draw_convergence() -> None:
        if "convergence.png" not in images:
            images["convergence.png"] = _convergence(attempts)

    def on_event(event: dict) -> None:
        # the convergence plot is drawn while the worker simulates (its first event,
        # "report_started", comes before the recorded runs), then the waveforms
        draw_convergence()
        draw_waveforms(event)

    # the candidates' code runs in a worker; this process only plots the numbers
    images: dict[str, bytes] = {}
    pool = WorkerPool({"problems": problems, "nominal": nominal}, spares=False)
    try:
        worker = pool.get()
        try:
            data = worker.request(
                {
                    "task": "report",
                    "controllers": [
                        (f"initial: {first.class_name}", _spec(first)),
                        (f"final: {best.class_name}", _spec(best)),
                    ],
                },
                on_event=on_event,
            )
        finally:
            worker.close()
    finally:
        pool.close()
    draw_convergence()  # (a worker that sent no event)
    if not data.get("ok"):
        raise ValueError(f"{run_dir}: the report's simulations failed: {data.get('reason')}")
    if not waves:
        raise ValueError(f"{run_dir}: the report's worker sent no recorded runs")
    loop_png, loop_rows, loop_note = _linear(data["linear"])
    if loop_png is not None:
        images["loop.png"] = loop_png
    for name, image in images.items():
        (out / name).write_bytes(image)
    isolation = next((e for e in reversed(events) if e["type"] == "workers"), None)

    by_id = {a.id: a for a in attempts}
    lineage, a = [], best
    while a is not None:
        lineage.append(a)
        a = by_id.get(a.candidate.parent) if a.candidate.parent is not None else None
    lineage.reverse()
    calls = [e for e in events if e["type"] == "llm_call"]
    u = usage_of(calls)
    wall = active_time(events)
    usage = {
        "calls": f"{u['calls']} ({u['fresh_calls']} answered, {u['cached_calls']} replayed "
        f"from the cache, {u['failed_calls']} failed)",
        "prompt tokens": u["prompt_tokens"],
        "completion tokens": u["completion_tokens"],
        "cost (USD)": cost_text(u),
    }
    baselines = [e for e in events if e["type"] == "baseline"]
    spec = nominal_problem.objective.spec
    stop = finished["stop_reason"] if finished else "run not finished"
    md = [
        f"# Design report: {Path(run_dir).name}",
        "",
        f"Plant: {config['plant']}",
        "",
        f"Policy: **{config['policy']}**; stop: {stop}; "
        f"wall time {wall:.0f} s; attempts {len(attempts)} "
        f"({sum(a.ok for a in attempts)} tuned, {sum(not a.ok for a in attempts)} rejected).",
        "",
        "LLM usage: " + ", ".join(f"{k} {v}" for k, v in usage.items()),
        "",
        "Candidate isolation: "
        + (
            f"{isolation['isolation']} ({isolation['text']})"
            if isolation
            else "not recorded (a run from an older version)"
        )
        + _ran_on_text(events)
        + ".",
        "",
        f"**Final controller: {best.class_name}, J = {best.cost:.4g}; "
        f"{best.diagnosis.verdict.text()}.**",
        "",
        "## Convergence",
        "",
        "![convergence](convergence.png)",
        "",
        "## Waveforms",
        "",
        "![waveforms](waveforms.png)",
        "",
    ]
    if data.get("loops"):
        loop_head, loop_table = _loop_rows(data["loops"], nominal_problem.objective.spec)
        md += [
            "## Ideal loop and as implemented (final controller)",
            "",
            f"The design was tuned and judged as implemented ({effects_text}); the "
            "verdict is that loop's. The ideal loop (no ADC, noise or PWM effects) beside "
            "it, worst case over each case:",
            "",
            _md_table(loop_head, loop_table),
            "",
        ]
    if "envelope.png" in images:
        md += ["## Uncertainty batch", "", "![envelope](envelope.png)", ""]
    md += ["## Linear analysis of the final loop", ""]
    if loop_png is not None:
        md += [
            "Linearised with JAX derivatives at the state the nominal run ends in; loop "
            "broken at the plant input, L = -K P (see `gencontrol_jax.analysis`)."
            + (
                " The linearisation is of the ideal loop (quantisation and noise do not "
                "linearise; the computation delay does)."
                if effects is not None
                else ""
            ),
            "",
            "![loop](loop.png)",
            "",
            _md_table(["figure", "value"], loop_rows),
            "",
        ]
    else:
        md += [loop_note, ""]
    tf_text = _transfer_text(data.get("transfer_functions"))
    if tf_text:
        md += [
            "## Controller transfer functions",
            "",
            "The final controller as `u = C(s) (F(s) r - y)`, and the Tustin `C(z)`, `F(z)` "
            "its discrete law runs at the control period "
            "(`controller.transfer_functions(dt)`, `.to_control()` for python-control).",
            "",
            "```",
            tf_text,
            "```",
            "",
        ]
    spec_head, spec_rows = _spec_rows(best, spec)
    md += [
        "## Verdict (final controller)",
        "",
        "The spec is met only if every check below passed.",
        "",
        _md_table(["check", "result", "J", "detail"], _check_rows(best)),
        "",
        "## Spec compliance (final controller, worst case of each check)",
        "",
        _md_table(spec_head, spec_rows),
        "",
        "## J by term (final controller)",
        "",
        "Each shape term is weight x value / limit (1.0 at the bound), or over its "
        "reference scale where the spec sets no limit; the terms sum to J.",
        "",
        _md_table(
            ["term", "weight", "value (normalised)", "contribution", "share of J"], _term_rows(best)
        ),
        "",
        "## Against the tuned templates",
        "",
        _md_table(
            [
                "controller",
                "J (same budget)",
                "spec",
                "overshoot nominal / batch",
                "ess nominal / batch",
            ],
            _comparison_rows(best, baselines),
        ),
        "",
        "## Lineage",
        "",
        _md_table(
            ["attempt", "structure", "J", "move", "reason"],
            [
                [a.id, a.class_name, f"{a.cost:.4g}", a.candidate.move, a.candidate.rationale]
                for a in lineage
            ],
        ),
        "",
        "## All attempts",
        "",
        _md_table(
            ["attempt", "origin", "structure", "J", "spec", "result"],
            [
                [
                    a.id,
                    a.candidate.origin,
                    a.class_name or "?",
                    f"{a.cost:.4g}" if a.ok else "-",
                    (
                        "met"
                        if a.diagnosis.passed
                        else "unverified"
                        if a.diagnosis.verdict.pending and not a.diagnosis.verdict.failed
                        else "not met"
                    )
                    if a.ok
                    else "-",
                    "tuned" if a.ok else a.failure,
                ]
                for a in attempts
            ],
        ),
        "",
        "## Final controller",
        "",
        "Gains: " + ", ".join(f"`{k} = {v}`" for k, v in best.gains.items()),
        "",
        "Diagnosis:",
        "",
        "```",
        best.diagnosis.to_text(),
        "```",
        "",
        "```python",
        best.candidate.source.rstrip(),
        "```",
        "",
    ]
    text = "\n".join(md)
    (out / "report.md").write_text(text)
    (out / "report.html").write_text(_html(text, images))
    (out / "report.json").write_text(
        json.dumps(
            {
                "best": best.to_dict(),
                "usage": usage,
                "verification": verification,
                "implementation": effects_text or None,
                "loops": data.get("loops"),
            },
            default=str,
        )
    )
    return {
        "markdown": out / "report.md",
        "html": out / "report.html",
        "images": [out / n for n in images],
    }


def _html(markdown: str, images: dict) -> str:
    """A small Markdown subset to HTML with the PNGs inlined (no external files)."""
    body, in_code, table = [], False, []

    def flush_table():
        if table:
            rows = [r.strip("|").split("|") for r in table if not set(r) <= set("|-")]
            head, *rest = rows
            body.append(
                "<table><tr>"
                + "".join(f"<th>{html.escape(c.strip())}</th>" for c in head)
                + "</tr>"
                + "".join(
                    "<tr>" + "".join(f"<td>{html.escape(c.strip())}</td>" for c in r) + "</tr>"
                    for r in rest
                )
                + "</table>"
            )
            table.clear()

    for line in markdown.splitlines():
        if line.startswith("```"):
            flush_table()
            body.append("</pre>" if in_code else "<pre>")
            in_code = not in_code
        elif in_code:
            body.append(html.escape(line))
        elif line.startswith("|"):
            table.append(line)
            continue
        else:
            flush_table()
            if line.startswith("!["):
                name = line[line.index("(") + 1 : line.index(")")]
                data = base64.b64encode(images[name]).decode()
                body.append(f'<p><img alt="{name}" src="data:image/png;base64,{data}"></p>')
            elif line.startswith("## "):
                body.append(f"<h2>{html.escape(line[3:])}</h2>")
            elif line.startswith("# "):
                body.append(f"<h1>{html.escape(line[2:])}</h1>")
            elif line.strip():
                esc = html.escape(line)
                esc = esc.replace("**", "<b>", 1).replace("**", "</b>", 1)
                body.append(f"<p>{esc}</p>")
    flush_table()
    style = (
        "body{font-family:sans-serif;max-width:1000px;margin:2em auto;}"
        "table{border-collapse:collapse;font-size:90%}td,th{border:1px solid #ccc;"
        "padding:3px 6px;vertical-align:top}pre{background:#f6f6f6;padding:8px;"
        "overflow-x:auto}img{max-width:100%}"
    )
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>gencontrol report"
        f"</title><style>{style}</style></head><body>{''.join(body)}</body></html>"
    )
