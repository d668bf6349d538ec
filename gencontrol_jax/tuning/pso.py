"""The lower level: evosax PSO over a controller's gains, then an optional gradient polish.

One generation = ``ask`` -> clip to the unit cube -> score the whole swarm
(particles x scenarios) in **one** ``vmap`` -> ``tell``. The scoring is one jitted
program per controller structure and problem shape (every generation of every run of
that structure calls it, whatever the number of generations); the optimiser's own steps
are programs of their own, the same for every structure of a population, dimension and
swarm count (at XLA's default level, as the scoring: at LLVM -O0 their multiply-adds
round differently). The swarm axis is
split over all local devices with ``shard_map`` (padded to a multiple of the device
count with copies of particle 0 whose costs are dropped, so the same seed gives the same
swarm on any device count).
"""

import functools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .. import _program_cache as program_cache
from .._threads import with_this_threads_jax_settings
from ..controllers import AbstractController
from .problem import Evaluation, Problem, evaluation_from_swarm
from .space import ParameterSpace

TRACE_COUNTS = {"swarm_cost": 0, "score": 0, "optimiser": 0}
"""How many times the swarm cost, the scoring program and the optimiser's programs
have been traced (tests assert they do not grow)."""


@dataclass(frozen=True)
class PSOSettings:
    """evosax PSO coefficients (its defaults)."""

    inertia: float = 0.75
    cognitive: float = 1.5
    social: float = 2.0


@dataclass(frozen=True)
class PolishResult:
    cost_before: float
    cost_after: float
    accepted: bool
    steps: int
    history: np.ndarray

    @property
    def gain(self) -> float:
        """Relative drop of J, ``(J_pso - J_polished) / J_pso`` (0 when rejected)."""
        if not self.accepted or self.cost_before == 0:
            return 0.0
        return (self.cost_before - self.cost_after) / self.cost_before


@dataclass(frozen=True)
class TuneResult:
    controller: AbstractController
    cost: float
    unit_point: np.ndarray
    best_history: np.ndarray
    generation_history: np.ndarray
    population: int
    generations: int
    devices: int
    wall_time: float
    gains: dict = field(default_factory=dict)
    polish: PolishResult | None = None
    #: independent swarms tuned side by side (``tune(..., swarms=k)``) and each one's
    #: best J (the result is the best swarm's; ``()`` for one swarm)
    swarms: int = 1
    swarm_costs: tuple[float, ...] = ()
    #: ``controller`` on ``problem`` as :func:`evaluate` reports it, from the simulations
    #: the swarm scored it with (``None`` after an accepted polish: :func:`evaluate` it)
    evaluation: Evaluation | None = None

    @property
    def evaluations(self) -> int:
        return self.swarms * self.population * (self.generations + 1)


def _swarm_cost(z_pop, space: ParameterSpace, template, problem: Problem, details: bool = False):
    TRACE_COUNTS["swarm_cost"] += 1
    # Members x particles as one flat lane axis (Problem.member_swarm_scores): XLA's loops
    # vectorise over all of them at once.
    controllers = jax.vmap(lambda z: space.decode(z, template))(z_pop)
    costs, out = problem.member_swarm_scores(controllers, details)
    j = problem.objective.combine(costs.T)
    if not details:
        return j
    # the gains each particle was simulated with, as this program decoded them
    out["gains"] = [getattr(controllers, n) for n in space.names]
    return j, out


def swarm_cost(z_pop, space, template, problem, mesh: Mesh | None, details: bool = False):
    """J of every particle ``z_pop[i]`` (sharded over ``mesh`` when it has >1 device);
    with ``details``, ``(J, details)``: every particle's evaluation from the same
    simulations and the gains it was simulated with
    (:meth:`Problem.member_swarm_scores`; ``"gains"``: each gain, in the
    :class:`ParameterSpace`'s order), with the particle axis first."""
    if mesh is None or mesh.size == 1:
        return _swarm_cost(z_pop, space, template, problem, details)
    dyn, stat = eqx.partition((space, template, problem), eqx.is_array)

    def local(z, dyn):
        sp, tm, pr = eqx.combine(dyn, stat)
        return _swarm_cost(z, sp, tm, pr, details)

    # the swarm is padded to a multiple of the device count with copies of particle 0
    # (their costs are dropped): the optimiser sees exactly the population it asked for,
    # so a seed gives the same swarm on any number of devices
    n = z_pop.shape[0]
    pad = -n % mesh.size
    z_all = jnp.concatenate([z_pop, jnp.repeat(z_pop[:1], pad, axis=0)]) if pad else z_pop
    out = jax.shard_map(
        local,
        mesh=mesh,
        in_specs=(PartitionSpec("swarm"), PartitionSpec()),
        out_specs=PartitionSpec("swarm"),
        check_vma=False,
    )(z_all, dyn)
    return jax.tree.map(lambda a: a[:n], out)


@functools.lru_cache(maxsize=64)
def _strategy(population: int, dim: int):
    # evosax builds arrays when imported, which would start JAX's backend on
    # `import gencontrol_jax` (before the user can choose host devices)
    from evosax.algorithms import PSO

    return PSO(population_size=population, solution=jnp.zeros((dim,)))


def _params(strategy, settings: PSOSettings):
    return strategy.default_params.replace(
        inertia_coeff=settings.inertia,
        cognitive_coeff=settings.cognitive,
        social_coeff=settings.social,
    )


def _start(key, z_first, population: int, n_steps: int):
    """One swarm's initial population, initialisation key and ``n_steps`` step keys
    (step 0's is unused)."""
    k_init, k_run = jax.random.split(key)
    k_pop, k_init = jax.random.split(k_init)
    pop = jax.random.uniform(k_pop, (population, z_first.shape[-1]))
    pop = pop.at[: z_first.shape[0]].set(z_first)
    keys = jnp.concatenate([k_run[None], jax.random.split(k_run, n_steps - 1)])
    return pop, k_init, keys


#: the restarts' keys are folded from ``fold_in(key, SWARM_TAG)``, not from ``key``
#: itself: a caller's own ``fold_in(key, 1)`` (the design loop's second swarm of a near
#: miss) is then no restart's key
SWARM_TAG = 0x5357524D


def swarm_keys(key: jax.Array, swarms: int) -> jax.Array:
    """The keys of ``swarms`` independent swarms: ``key`` itself (swarm 0 is the
    one-swarm run), then ``fold_in(fold_in(key, SWARM_TAG), i)`` for swarm ``i >= 1``."""
    base = jax.random.fold_in(key, SWARM_TAG)
    return jnp.stack([key] + [jax.random.fold_in(base, i) for i in range(1, swarms)])


#: XLA's options for the programs that only set a run up (the initial population and
#: every step's key, ``_placeholder``, and the folded attempt key): LLVM's optimisations
#: off. Their work is integer arithmetic (threefry) and exact float steps, so the bits
#: are those of the default level (tests/test_program_cache.py), and at the default
#: level their compile cost far more than their microseconds of work
#: (benchmarks/compile_breakdown.py --setup-baseline measures both levels). Not for
#: ``init``, ``ask`` and ``tell``: at -O0 their multiply-adds round differently (no
#: fused multiply-adds), and the swarm's J moved.
SETUP_OPTIONS = {"xla_backend_optimization_level": 0}


def _strong(tree):
    # strong types: a weak one in a returned state would key the next call anew
    return jax.tree.map(lambda x: jax.lax.convert_element_type(x, x.dtype), tree)


@program_cache.jit(compiler_options=SETUP_OPTIONS)
def _placeholder(key, z_first, strategy, n_steps: int, swarms: int):
    """The initial population, the initialisation key and each step's key (step 0's is
    unused: it scores the initial population; steps 1..G are the generations): one
    program for everything before the swarm runs (as eager operations each would be
    compiled on its own). With ``swarms > 1`` every array gets a leading swarm axis;
    every swarm starts from ``z_first``."""
    z_first = jnp.atleast_2d(jnp.asarray(z_first, jnp.result_type(float)))
    n = strategy.population_size
    if swarms == 1:
        pop, k_init, keys = _start(key, z_first, n, n_steps)
    else:
        pop, k_init, keys = jax.lax.map(  # (a loop: see _over_swarms)
            lambda k: _start(k, z_first, n, n_steps), swarm_keys(key, swarms)
        )
        keys = jnp.moveaxis(keys, 0, 1)  # (step, swarm)
    return pop, k_init, tuple(keys[i] for i in range(n_steps))


def _over_swarms(fn, swarms: int):
    """``fn`` for each swarm in turn (``lax.map`` over every argument but the last, the
    params) when there are several: a loop, not vmap (the optimiser's steps are small
    beside the simulation, and their batched form compiled markedly longer)."""
    if swarms == 1:
        return fn

    def mapped(*args):
        *batched, p = args
        return jax.lax.map(lambda a: fn(*a, p), tuple(batched))

    return mapped


@program_cache.jit
def _init(k_init, pop0, fit, strategy, params, swarms: int):
    """Step 0: the optimiser's state from the initial population and its fitness."""
    TRACE_COUNTS["optimiser"] += 1
    return _strong(_over_swarms(strategy.init, swarms)(k_init, pop0, fit, params))


@program_cache.jit
def _ask(state, key, strategy, params, swarms: int):
    """A generation's positions (clipped into the unit cube), the state ``tell`` takes
    and its key, from the step's key."""
    TRACE_COUNTS["optimiser"] += 1
    if swarms == 1:
        k_ask, k_tell = jax.random.split(key)
    else:
        split = jax.vmap(jax.random.split)(key)
        k_ask, k_tell = split[:, 0], split[:, 1]
    asked, asked_state = _over_swarms(strategy.ask, swarms)(k_ask, state, params)
    return jnp.clip(asked, 0.0, 1.0), _strong(asked_state), k_tell


@program_cache.jit
def _tell(k_tell, pop, fit, asked_state, strategy, params, swarms: int):
    """The state after a generation scored ``fit`` at ``pop``."""
    TRACE_COUNTS["optimiser"] += 1
    told, _ = _over_swarms(strategy.tell, swarms)(k_tell, pop, fit, asked_state, params)
    return _strong(told)


@program_cache.jit
def _score(pop, fitness_fn, args, swarms: int, replicated):
    """Every particle of every swarm scored in one ``fitness_fn`` call (a wider lane
    axis for several swarms): ``(J, details or None)``. A fitness may return ``(J,
    details)``, a pytree with the particle axis first (``swarm_cost(..., details=True)``);
    the details stay sharded like the swarm, J is replicated (``replicated``: the
    mesh's; the optimiser's programs then see the same input sharding every step)."""
    TRACE_COUNTS["score"] += 1
    if swarms == 1:
        out = fitness_fn(pop, args)
    else:
        out = fitness_fn(pop.reshape(-1, pop.shape[-1]), args)
        out = jax.tree.map(lambda a: a.reshape(pop.shape[:2] + a.shape[1:]), out)
    fit, details = out if isinstance(out, tuple) else (out, None)
    if replicated is not None:
        fit = jax.lax.with_sharding_constraint(fit, replicated)
    return fit, details


def _compile_optimiser_beside(
    k_init, pop0, key, strategy, params, swarms, replicated
) -> threading.Thread:
    """The optimiser's programs (``_init``, ``_ask``, ``_tell``) compiled in a thread of
    their own, started as step 0's scoring program has been lowered: they trace while
    XLA compiles that one outside the interpreter's lock, and compile beside it. The
    thread runs each once on a stand-in fitness of the scoring program's shape, dtype
    and placement (the programs are the same for any values; its results are dropped);
    a call of one of them meanwhile waits for its compile (the program cache's
    per-program lock), and any error here is left to the steps' own calls to meet.
    Where this thread would key programs unlike the calling one (JAX settings of the
    caller's own, beyond those it hands on), it compiles nothing: the steps compile
    them, as without it."""
    shape = pop0.shape[:-1]  # ([swarm,] particle)
    alike = program_cache.keyed_alike()

    def stand_in():
        """Zeros placed as the scoring program's fitness is (part of a program's key):
        replicated over the mesh; else where the population is, committed or not (the
        swarm's arrays are where a committed problem is: see :func:`minimize`)."""
        zeros = np.zeros(shape, jnp.result_type(float))
        if replicated is not None:
            return jax.device_put(zeros, replicated)
        return jax.device_put(zeros, pop0.sharding) if pop0.committed else jax.device_put(zeros)

    def body() -> None:
        if not alike():
            return
        try:
            fit = stand_in()
            state = _init(k_init, pop0, fit, strategy, params, swarms)
            pop, asked_state, k_tell = _ask(state, key, strategy, params, swarms)
            _tell(k_tell, pop, fit, asked_state, strategy, params, swarms)
        except Exception:  # (the steps' calls compile it themselves, and raise)
            pass

    run = with_this_threads_jax_settings(body)
    thread = threading.Thread(target=run, name="gencontrol-optimiser-compile", daemon=True)
    thread.start()
    return thread


def device_mesh(devices=None) -> Mesh:
    devices = jax.local_devices() if devices is None else list(devices)
    return Mesh(np.array(devices), ("swarm",))


@dataclass(frozen=True)
class SwarmResult:
    best: np.ndarray
    cost: float
    best_history: np.ndarray
    generation_history: np.ndarray
    population: int
    swarms: int = 1
    #: each swarm's all-time best J (``(swarms,)``; None for one swarm): ``best`` and
    #: ``cost`` are the best swarm's, ``best_history`` the best of any swarm so far
    swarm_costs: np.ndarray | None = None
    #: with a fitness that returns ``(J, details)``: ``best``'s details, from the
    #: program that scored it (host arrays; None otherwise)
    details: object = None


def minimize(
    fitness_fn: Callable,
    args,
    z_first: jax.Array,
    *,
    key: jax.Array,
    population: int = 64,
    generations: int = 40,
    chunk: int = 10,
    settings: PSOSettings = PSOSettings(),
    progress: Callable[[int, float], None] | None = None,
    mesh: Mesh | None = None,
    swarms: int = 1,
) -> SwarmResult:
    """PSO over the unit cube ``[0, 1]^d``: the engine under :func:`tune`.

    ``fitness_fn(population, args) -> (population,)`` (or ``-> (J, details)``,
    ``details`` a pytree with the particle axis first: ``SwarmResult.details`` is then
    the best particle's, from the step that found it) scores a whole swarm in one call
    (a module-level function, so repeated runs hit the compile cache); ``args`` is a
    pytree (arrays dynamic, everything else static). ``z_first`` (``(d,)`` or ``(k, d)``)
    seeds the first particles; the others are uniform. Positions are clipped into the
    cube after every ``ask``. ``swarms`` independent swarms (keys :func:`swarm_keys`,
    each seeded with ``z_first``) run side by side, all their particles scored in one
    ``fitness_fn`` call per generation. ``progress(step, best_J)`` at every ``chunk``-th
    step and at the last.
    Returns the all-time best point, its fitness and the per-generation history (of
    all swarms: the best of any swarm so far).
    """
    if population < 2 or generations < 1:
        raise ValueError(
            f"PSO: population must be >= 2 and generations >= 1, got {population}, {generations}"
        )
    if not isinstance(swarms, (int, np.integer)) or isinstance(swarms, bool) or swarms < 1:
        raise ValueError(f"PSO: swarms must be an integer >= 1, got {swarms!r}")
    swarms = int(swarms)
    if not isinstance(z_first, jax.Array):
        z_first = np.asarray(z_first, dtype=jnp.result_type(float))
    if z_first.ndim == 2 and z_first.shape[0] > population:
        z_first = z_first[:population]
    strategy = _strategy(population, int(z_first.shape[-1]))
    params = _params(strategy, settings)
    n_steps = generations + 1
    every = max(1, int(chunk))
    pop0, k_init, keys = _placeholder(key, z_first, strategy, n_steps, swarms)
    replicated = None
    if mesh is not None and mesh.size > 1:
        # the optimiser's arrays replicated over the mesh, in and out of every program:
        # each program then sees the same input shardings every step (one compile)
        replicated = NamedSharding(mesh, PartitionSpec())
        pop0, k_init, keys = jax.device_put((pop0, k_init, keys), replicated)
        # (the problem's and the optimiser's parameters too, once: as single-device
        # arrays they were copied to every device at every call)
        dyn, static = eqx.partition((args, params), eqx.is_array)
        args, params = eqx.combine(jax.device_put(dyn, replicated), static)
    else:
        placed = next(
            (a for a in jax.tree.leaves(args) if isinstance(a, jax.Array) and a.committed), None
        )
        if placed is not None:
            # a problem committed to a device: the swarm's arrays there too, so that step
            # 0 and the generations (whose arrays the optimiser's programs commit there)
            # run one scoring program, not two
            pop0, k_init, keys = jax.device_put((pop0, k_init, keys), placed.sharding)
    # Step 0 scores the initial population and initialises the optimiser with it; every
    # later step is a generation (ask, clip, score, tell). Only the scoring program
    # depends on the structure: the optimiser's are the same for every structure of
    # this population and dimension. The steps are dispatched without waiting for
    # them; the host reads their results at the progress reports and at the end.
    fits, bests, picks = [], [], []
    # (the optimiser's programs compile beside step 0's scoring program's backend compile)
    optimiser = (k_init, pop0, keys[min(1, n_steps - 1)], strategy, params, swarms, replicated)
    beside: list[threading.Thread] = []
    with program_cache.after_lowering(lambda: beside.append(_compile_optimiser_beside(*optimiser))):
        fit, details = _score(pop0, fitness_fn, args, swarms, replicated)
    state = _init(k_init, pop0, fit, strategy, params, swarms)
    pop = pop0
    for step in range(n_steps):
        if step > 0:
            pop, asked_state, k_tell = _ask(state, keys[step], strategy, params, swarms)
            fit, details = _score(pop, fitness_fn, args, swarms, replicated)
            state = _tell(k_tell, pop, fit, asked_state, strategy, params, swarms)
        fits.append(fit)
        bests.append(state.best_fitness)
        picks.append(None if details is None else (pop, details))
        if progress is not None and ((step > 0 and step % every == 0) or step == n_steps - 1):
            progress(step, float(np.min(np.asarray(state.best_fitness))))
    fits, bests, picks = jax.device_get((fits, bests, picks))  # (all copies at once)
    for thread in beside:  # (done long since: the steps called its programs)
        if thread is not None:
            thread.join()
    fits = np.stack(fits)  # (step, [swarm,] particle)
    gen_all = np.min(np.where(np.isnan(fits), np.inf, fits), axis=-1)  # (step 0 included)
    best_hist = np.stack(bests)[1:]
    gen_hist = gen_all[1:]
    best, cost, costs = np.asarray(state.best_solution), np.asarray(state.best_fitness), None
    winner = None
    if swarms > 1:
        # (evosax keeps failed evaluations out of the bests as inf, never NaN; the first
        # of equal swarms wins)
        costs = cost
        winner = int(np.argmin(costs))
        best, cost = best[winner], costs[winner]
        best_hist, gen_hist = best_hist.min(axis=1), gen_hist.min(axis=1)
    details = None
    if picks[0] is not None:
        steps = jax.tree.map(lambda *a: np.stack(a), *picks)
        del picks
        details = _best_details(gen_all, (fits, *steps), best, float(cost), winner)
    return SwarmResult(
        best=best,
        cost=float(cost),
        best_history=best_hist,
        generation_history=gen_hist,
        population=population,
        swarms=swarms,
        swarm_costs=costs,
        details=details,
    )


def _best_details(gen_best: np.ndarray, scored, best: np.ndarray, cost: float, winner):
    """The all-time best particle's details (of swarm ``winner``; ``None`` for one
    swarm) from every step's ``(fitness, positions, details)`` (``scored``: a leading
    step axis, then [swarm,] particle): the step where evosax's rule took its best
    (step 0 always, a later one when its best is strictly lower; NaN counts as inf) and
    its lowest particle (the first of equals, as ``argmin``). Checked against the
    optimiser's own best, its point ``best`` to the bit and its J ``cost``: ``None``
    if they disagree. The details are copies (not views of every step's)."""
    fit, pop, details = scored
    at = (lambda a, t: a[t]) if winner is None else (lambda a, t: a[t, winner])
    g = gen_best if winner is None else gen_best[:, winner]
    # the rule keeps the first step with the lowest best (``gen_best`` has NaN as inf)
    chosen = int(np.argmin(g))
    row = at(fit, chosen)
    i = int(np.argmin(np.where(np.isnan(row), np.inf, row)))
    if not (row[i] == cost and np.array_equal(at(pop, chosen)[i], best)):
        return None
    return jax.tree.map(lambda a: np.array(at(a, chosen)[i]), details)


def _controller_fitness(z_pop, args):
    space, template, problem, mesh = args
    return swarm_cost(z_pop, space, template, problem, mesh, details=True)


def tune(
    problem: Problem,
    controller: AbstractController,
    *,
    key: jax.Array,
    population: int = 64,
    generations: int = 40,
    chunk: int = 10,
    settings: PSOSettings = PSOSettings(),
    devices=None,
    polish_steps: int = 0,
    polish_lr: float = 0.02,
    seeds: tuple[AbstractController, ...] = (),
    progress: Callable[[int, float], None] | None = None,
    swarms: int = 1,
) -> TuneResult:
    """Tune ``controller``'s gains on ``problem`` with PSO (then optionally polish).

    **Arguments:**

    - ``problem``: a :class:`Problem` (nominal or batch).
    - ``controller``: a template instance; its gains seed one particle, the rest are
      uniform in the bounds (log-uniform where declared). The order is that of
      :func:`evaluate`: ``(problem, controller)``.
    - ``key``: PRNG key (keyword-only; same key, same result).
    - ``population``, ``generations``: swarm size (exactly; the sharded evaluation pads
      it) and number of generations.
    - ``chunk``: generations between ``progress`` calls (the last is always reported);
      it changes no result and no program.
    - ``devices``: devices to shard the swarm over (default: all local devices).
    - ``polish_steps``: Adam steps on ``jax.grad`` of J from the PSO best (same unit-cube
      parameters and bounds); the polished gains are kept only if J drops.
    - ``seeds``: more controllers of the same structure whose gains seed particles
      (for instance the gains a parent structure was tuned to).
    - ``progress``: ``progress(generations_done, best_J)`` every ``chunk`` generations
      and after the last.
    - ``swarms``: independent swarms of ``population`` particles each, run side by
      side in the same programs (restarts: swarm 0 is the one-swarm run with ``key``,
      swarm ``i`` the one-swarm run with :func:`swarm_keys`'s key ``i``); every generation scores
      all their particles in one call, ``swarms x population x members`` lanes. The
      result is the best swarm's (``swarm_costs``: each one's J). A different PSO
      scheme from one swarm: the same key gives another result, and ``swarms`` times
      the simulations.

    Returns a :class:`TuneResult` with the all-time best controller and the J history.

    Example::

        problem = Problem.build(*paper_case())
        template = get_template("cascaded_pi").default(paper_case().nominal_values())
        result = tune(problem, template, key=jax.random.key(0), population=32, generations=20)
    """
    if isinstance(problem, AbstractController) or not isinstance(problem, Problem):
        raise TypeError(
            "tune(problem, controller, *, key=...): the first argument must be a Problem "
            f"and the second a controller, got {type(problem).__name__} and "
            f"{type(controller).__name__}"
        )
    t0 = time.perf_counter()
    problem = problem.with_current_zeros()
    mesh = device_mesh(devices)
    space = ParameterSpace.of(controller)
    swarm = minimize(
        _controller_fitness,
        (space, controller, problem, mesh),
        _encode(space, (controller, *seeds)),
        key=key,
        population=population,
        generations=generations,
        chunk=chunk,
        settings=settings,
        progress=progress,
        mesh=mesh,
        swarms=swarms,
    )
    z_best, cost = jax.device_put(swarm.best), swarm.cost  # (jnp.asarray compiles a copy)
    polish = None
    if polish_steps > 0:
        z_pol, j_pol, hist = _polish(z_best, space, controller, problem, polish_steps, polish_lr)
        j_pol = float(j_pol)
        accepted = bool(np.isfinite(j_pol) and j_pol < cost)
        polish = PolishResult(
            cost, j_pol if accepted else cost, accepted, polish_steps, np.asarray(hist)
        )
        if accepted:
            z_best, cost = z_pol, j_pol
    evaluation = None
    if swarm.details is not None and (polish is None or not polish.accepted):
        # the gains the swarm simulated the best particle with, as its program decoded
        # them (an eager decode of the unit point may round a gain differently in its
        # last bit), and their evaluation from the same simulations: J is exactly theirs
        best = space.assign(controller, dict(zip(space.names, swarm.details["gains"])))
        evaluation = evaluation_from_swarm(problem, cost, swarm.details)
    else:
        best = space.decode(z_best, controller)
    return TuneResult(
        controller=best,
        cost=cost,
        unit_point=np.asarray(z_best),
        best_history=swarm.best_history,
        generation_history=swarm.generation_history,
        population=population,
        generations=generations,
        devices=mesh.size,
        wall_time=time.perf_counter() - t0,
        gains=space.describe(best),
        polish=polish,
        swarms=swarm.swarms,
        swarm_costs=() if swarm.swarm_costs is None else tuple(float(c) for c in swarm.swarm_costs),
        evaluation=evaluation,
    )


def _fold(seed, data):
    key = jax.random.key(seed)
    for d in data:
        key = jax.random.fold_in(key, d)
    return key


_folded_key = program_cache.jit(_fold, compiler_options=SETUP_OPTIONS)


def folded_key(seed: int, *data: int) -> jax.Array:
    """``fold_in(... fold_in(key(seed), data[0]) ..., data[-1])``, the same key, from one
    stored program (eager, each of its operations is compiled in every fresh worker);
    eager for anything but ints in ``[0, 2**31)``."""
    values = (seed, *data)
    # (non-negative ints only: a negative seed's key has another high word under x64)
    if all(isinstance(v, (int, np.integer)) and 0 <= v < 2**31 for v in values):
        return _folded_key(np.asarray(seed, np.int32), tuple(np.asarray(d, np.int32) for d in data))
    return _fold(seed, data)


@program_cache.jit
def _encode(space: ParameterSpace, controllers: tuple) -> jax.Array:
    """The unit-cube points of ``controllers``, stacked (one program)."""
    return jnp.stack([space.encode(c) for c in controllers])


@eqx.filter_jit
def _polish(z0, space, template, problem, steps: int, lr: float):
    import optax  # here: only a polish needs it

    opt = optax.adam(lr)

    def loss(z):
        return problem.cost(space.decode(z, template))

    def step(carry, _):
        z, opt_state, best_z, best_j = carry
        j, g = jax.value_and_grad(loss)(z)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        better = j < best_j
        best_z = jnp.where(better, z, best_z)
        best_j = jnp.where(better, j, best_j)
        updates, opt_state = opt.update(g, opt_state, z)
        z = jnp.clip(optax.apply_updates(z, updates), 0.0, 1.0)
        return (z, opt_state, best_z, best_j), j

    carry = (z0, opt.init(z0), z0, jnp.asarray(jnp.inf, z0.dtype))
    (z, _, best_z, best_j), hist = jax.lax.scan(step, carry, None, length=steps)
    j_last = loss(z)
    best_z = jnp.where(j_last < best_j, z, best_z)
    best_j = jnp.minimum(j_last, best_j)
    return best_z, best_j, hist
