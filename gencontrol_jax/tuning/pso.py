"""The lower level: evosax PSO over a controller's gains, then an optional gradient polish.

One generation = ``ask`` -> clip to the unit cube -> score the whole swarm
(particles x scenarios) in **one** ``vmap`` -> ``tell``. Generations are fused in
``lax.scan``, in chunks of equal length so a caller can show progress between them
without recompiling (a run whose step count has no fitting divisor pads its last chunk
with steps that change nothing, so a second swarm of another length reuses the first
one's program); the swarm axis is split over all local devices with
``shard_map`` (padded to a multiple of the device count with copies of particle 0 whose
costs are dropped, so the same seed gives the same swarm on any device count). The whole
thing compiles once per controller structure and problem shape.
"""

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .. import _program_cache as program_cache
from ..controllers import AbstractController
from .problem import Evaluation, Problem, evaluation_from_swarm
from .space import ParameterSpace

TRACE_COUNTS = {"swarm_cost": 0}
"""How many times the swarm cost has been traced (tests assert it does not grow)."""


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
    #: steps per ``lax.scan`` call the swarm ran: another run of the structure on the
    #: problem with ``chunk=result.chunk, exact_chunk=True`` (any number of generations)
    #: runs this one's compiled program
    chunk: int = 0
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


def _start(key, z_first, strategy, params, total: int, n_steps: int):
    """One swarm's initial population, state (no fitness yet), initialisation key and
    ``total`` step keys (step 0's is unused; the steps after ``n_steps`` pad)."""
    k_init, k_run = jax.random.split(key)
    k_pop, k_init = jax.random.split(k_init)
    pop = jax.random.uniform(k_pop, (strategy.population_size, z_first.shape[-1]))
    pop = pop.at[: z_first.shape[0]].set(z_first)
    state = strategy.init(k_init, pop, jnp.zeros(strategy.population_size, pop.dtype), params)
    # strong types, as the scan returns them (a weak generation counter would retrace)
    state = jax.tree.map(lambda x: jax.lax.convert_element_type(x, x.dtype), state)
    keys = jnp.concatenate([k_run[None], jax.random.split(k_run, n_steps - 1)])
    pad = total - n_steps
    keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, axis=0)]) if pad else keys
    return pop, k_init, state, keys


#: the restarts' keys are folded from ``fold_in(key, SWARM_TAG)``, not from ``key``
#: itself: a caller's own ``fold_in(key, 1)`` (the design loop's second swarm of a near
#: miss) is then no restart's key
SWARM_TAG = 0x5357524D


def swarm_keys(key: jax.Array, swarms: int) -> jax.Array:
    """The keys of ``swarms`` independent swarms: ``key`` itself (swarm 0 is the
    one-swarm run), then ``fold_in(fold_in(key, SWARM_TAG), i)`` for swarm ``i >= 1``."""
    base = jax.random.fold_in(key, SWARM_TAG)
    return jnp.stack([key] + [jax.random.fold_in(base, i) for i in range(1, swarms)])


#: XLA's options for the programs that only set a run up (keys, the initial population,
#: the optimiser's first state): LLVM's optimisations off. Their work is integer
#: arithmetic (threefry) and exact float steps, so the bits are those of the default
#: level (tests/test_program_cache.py), and at the default level their compile cost far
#: more than their microseconds of work (benchmarks/compile_breakdown.py
#: --setup-baseline measures both levels).
SETUP_OPTIONS = {"xla_backend_optimization_level": 0}


@program_cache.jit(compiler_options=SETUP_OPTIONS)
def _placeholder(key, z_first, strategy, params, shape: tuple[int, int], n_steps: int, swarms: int):
    """The initial population, a state of the right structure (no fitness yet) and each
    chunk's scanned inputs (step keys, first-step flags, and whether the step is one of
    the run's ``n_steps`` or pads the last chunk): one program for everything before the
    swarm runs (as eager operations each would be compiled on its own). With
    ``swarms > 1`` every array of a swarm gets a leading swarm axis (the step keys a
    second one, after the step's); every swarm starts from ``z_first``."""
    z_first = jnp.atleast_2d(jnp.asarray(z_first, jnp.result_type(float)))
    # step 0 initialises (its key is unused), steps 1..G are the generations; the steps
    # after them pad the last chunk (their key: the last generation's, unused)
    n_chunks, length = shape
    total = n_chunks * length
    if swarms == 1:
        pop, k_init, state, keys = _start(key, z_first, strategy, params, total, n_steps)
    else:
        pop, k_init, state, keys = jax.lax.map(  # (a loop: see _run_chunk)
            lambda k: _start(k, z_first, strategy, params, total, n_steps), swarm_keys(key, swarms)
        )
        keys = jnp.moveaxis(keys, 0, 1)  # (step, swarm)
    index = jnp.arange(total)
    keys = keys.reshape((n_chunks, length, *keys.shape[1:]))
    first = (index == 0).reshape(shape)
    active = (index < n_steps).reshape(shape)
    chunks = tuple((keys[i], first[i], active[i]) for i in range(n_chunks))
    return pop, k_init, state, chunks


@program_cache.jit
def _run_chunk(
    state, steps, pop0, k_init, strategy, params, fitness_fn, args, replicated, swarms: int
):
    """``len(steps)`` PSO steps in one ``lax.scan``. Step 0 of the run scores the
    initial population and initialises the swarm with it, every later one is a
    generation (ask, clip, score, tell): one scoring call in the program, so the swarm
    cost compiles once for the whole run. A step that pads the last chunk (not
    ``active``) leaves the state as it was. With ``swarms > 1`` the optimiser's steps
    run for each swarm in turn (``lax.map``) and every swarm's particles are scored in
    the one call (a wider lane axis)."""
    one = swarms == 1

    def over_swarms(fn):
        # (a loop over the swarms, not vmap: the optimiser's steps are small beside the
        # simulation, and their batched form made the program compile markedly longer)
        if one:
            return fn

        def mapped(*args):  # every argument mapped over but the last (the params)
            *batched, p = args
            return jax.lax.map(lambda a: fn(*a, p), tuple(batched))

        return mapped

    ask = over_swarms(strategy.ask)
    init = over_swarms(strategy.init)
    tell = over_swarms(strategy.tell)

    def score(pop):
        # -> (J, details or None): a fitness may return ``(J, details)``, a pytree with
        # the particle axis first (swarm_cost(..., details=True))
        if one:
            out = fitness_fn(pop, args)
        else:
            out = fitness_fn(pop.reshape(-1, pop.shape[-1]), args)
            out = jax.tree.map(lambda a: a.reshape(pop.shape[:2] + a.shape[1:]), out)
        return out if isinstance(out, tuple) else (out, None)

    def step(state, inp):
        key, first, active = inp
        if one:
            k_ask, k_tell = jax.random.split(key)
        else:
            split = jax.vmap(jax.random.split)(key)
            k_ask, k_tell = split[:, 0], split[:, 1]
        asked, asked_state = ask(k_ask, state, params)
        pop = jnp.where(first, pop0, jnp.clip(asked, 0.0, 1.0))
        fit, details = score(pop)
        initial = init(k_init, pop0, fit, params)
        told, _ = tell(k_tell, pop, fit, asked_state, params)
        state = jax.tree.map(
            lambda a, b, c: jnp.where(first, a, jnp.where(active, b, c)), initial, told, state
        )
        gen_best = jnp.min(jnp.where(jnp.isnan(fit), jnp.inf, fit), axis=-1)
        # every particle's details, as the fitness left them (sharded like the swarm:
        # picking the best one here cost a gather across the devices every step)
        scored = None if details is None else (fit, pop, details)
        return state, (state.best_fitness, gen_best, scored)

    state, hist = jax.lax.scan(step, state, steps)
    if replicated is not None:
        # the state leaves as they came in (replicated), whatever sharding XLA propagated
        # from the sharded swarm cost: the next chunk's inputs are this one's (one compile)
        state = jax.lax.with_sharding_constraint(state, replicated)
    return state, hist


def _chunk_length(steps: int, chunk: int) -> int:
    """Steps per chunk (chunks of equal length: one compile): the largest divisor of
    ``steps`` not above ``chunk`` when it is at least half of ``chunk`` (no padding);
    otherwise (a prime count, say) the length from half of ``chunk`` to ``chunk`` that
    pads the last chunk least (the longer on a tie), not one step per call."""
    chunk = max(1, min(chunk, steps))
    divisor = chunk
    while steps % divisor:
        divisor -= 1
    if 2 * divisor >= chunk:
        return divisor
    lengths = range((chunk + 1) // 2, chunk + 1)
    return min(lengths, key=lambda n: (-steps % n, -n))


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
    chunk: int = 0  # steps per lax.scan call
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
    exact_chunk: bool = False,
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
    ``fitness_fn`` call per generation.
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
    length = max(1, chunk) if exact_chunk else _chunk_length(n_steps, chunk)
    shape = (-(-n_steps // length), length)
    pop0, k_pop_init, state, chunks = _placeholder(
        key, z_first, strategy, params, shape, n_steps, swarms
    )
    replicated = None
    if mesh is not None and mesh.size > 1:
        # replicated over the mesh in and out of every chunk: the first chunk then has
        # the inputs of every later one (no second compile)
        replicated = NamedSharding(mesh, PartitionSpec())
        pop0, k_pop_init, state = jax.device_put((pop0, k_pop_init, state), replicated)
    best_hist, gen_hist, picks = [], [], []
    for i in range(shape[0]):
        state, (best, gen_best, scored) = _run_chunk(
            state,
            chunks[i],
            pop0,
            k_pop_init,
            strategy,
            params,
            fitness_fn,
            args,
            replicated,
            swarms,
        )
        best_hist.append(np.asarray(best))  # (on the host: no indexing program)
        gen_hist.append(np.asarray(gen_best))
        picks.append(jax.tree.map(np.asarray, scored))
        if progress is not None:
            done = min((i + 1) * length, n_steps)  # steps of the run (not the padding)
            progress(done - 1, float(np.min(best_hist[-1][done - 1 - i * length])))
    gen_all = np.concatenate(gen_hist)[:n_steps]  # (step 0: the initial population)
    best_hist = np.concatenate(best_hist)[1:n_steps]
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
        steps = jax.tree.map(lambda *a: np.concatenate(a), *picks)
        del picks
        details = _best_details(gen_all, steps, best, float(cost), winner)
    return SwarmResult(
        best=best,
        cost=float(cost),
        best_history=best_hist,
        generation_history=gen_hist,
        population=population,
        chunk=length,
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
    exact_chunk: bool = False,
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
    - ``chunk``: generations per jitted ``lax.scan`` call between ``progress`` calls (at
      most; the last chunk is padded when the count has no divisor near it);
      ``exact_chunk``: exactly ``chunk`` (the last one padded, a run shorter than it
      too), as a second swarm in an earlier result's ``chunk`` to run its compiled
      program.
    - ``devices``: devices to shard the swarm over (default: all local devices).
    - ``polish_steps``: Adam steps on ``jax.grad`` of J from the PSO best (same unit-cube
      parameters and bounds); the polished gains are kept only if J drops.
    - ``seeds``: more controllers of the same structure whose gains seed particles
      (for instance the gains a parent structure was tuned to).
    - ``progress``: ``progress(generations_done, best_J)`` after each chunk.
    - ``swarms``: independent swarms of ``population`` particles each, run side by
      side in the same program (restarts: swarm 0 is the one-swarm run with ``key``,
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
        exact_chunk=exact_chunk,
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
        chunk=swarm.chunk,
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
