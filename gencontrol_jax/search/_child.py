"""Child process of the sandbox: load, trace and smoke-run one candidate controller."""

import pickle
import sys
import traceback


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[0] if msg else ''}"[:300]


def run(job: dict) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    import gencontrol_jax as gc  # noqa: F401  (host device setup)
    from gencontrol_jax.controllers import AbstractController, check_gains
    from gencontrol_jax.scenario import truncated
    from gencontrol_jax.search.sandbox import SandboxError, load_controller_class
    from gencontrol_jax.simulate import initial_state, rollout
    from gencontrol_jax.tuning import ParameterSpace

    stage = "load"
    try:
        cls = load_controller_class(job["source"])
        stage = "construct"
        ctrl = cls.default(job["nominal"])
        if not isinstance(ctrl, AbstractController):
            return {"ok": False, "reason": "default(nominal) did not return a controller"}
        check_gains(ctrl)
        space = ParameterSpace.of(ctrl)
        plant, scenario = job["plant"], job["scenario"]
        stage = "first step"
        r0, w0 = scenario.signals(0)
        x0 = initial_state(plant, scenario)
        meas = plant.measure(x0, w0)
        state = ctrl.init_state(meas, r0)
        u, state2 = ctrl(meas, r0, state, scenario.control_period)
        u = jnp.asarray(u)
        if u.shape not in ((), (1,)):
            return {
                "ok": False,
                "reason": f"the controller returned an input of shape {u.shape}, expected a scalar",
            }
        if jax.tree.structure(state) != jax.tree.structure(state2):
            return {
                "ok": False,
                "reason": "the state returned by __call__ has a different "
                "structure from init_state's",
            }
        if any(a.shape != b.shape for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(state2))):
            return {"ok": False, "reason": "the state returned by __call__ changes shape"}
        if not bool(jnp.isfinite(u).all()):
            return {
                "ok": False,
                "reason": "the controller returns a non-finite input (NaN/inf) "
                "at the first sample with its default gains",
            }
        stage = "trace and simulate"
        short = truncated(scenario, job["periods"])
        key = jax.random.key(0)
        zs = jnp.concatenate(
            [space.encode(ctrl)[None], jax.random.uniform(key, (job["n_gain_sets"] - 1, space.dim))]
        )

        @jax.jit
        def sims(zs):
            return jax.vmap(
                lambda z: rollout(plant, space.decode(z, ctrl), short, record=True).trajectory[
                    "command"
                ]
            )(zs)

        cmds = np.asarray(sims(zs))
        finite = np.isfinite(cmds).all(axis=1)
        if not finite.any():
            return {
                "ok": False,
                "reason": "the control law produces NaN/inf inputs for every "
                f"tested gain set within {job['periods']} periods",
            }
        return {
            "ok": True,
            "info": {
                "class": cls.__name__,
                "gains": list(space.names),
                "finite_gain_sets": int(finite.sum()),
            },
        }
    except SandboxError as e:
        return {"ok": False, "reason": str(e)}
    except (Exception, RecursionError) as e:  # untrusted code: report, never raise
        tb = traceback.extract_tb(e.__traceback__)
        where = next((f"line {f.lineno}" for f in reversed(tb) if f.filename == "<candidate>"), "")
        return {
            "ok": False,
            "reason": f"{stage} failed{' at ' + where if where else ''}: {_one_line(e)}",
        }


def main() -> None:
    job_path, out_path = sys.argv[1], sys.argv[2]
    with open(job_path, "rb") as f:
        job = pickle.load(f)
    result = run(job)
    with open(out_path, "wb") as f:
        pickle.dump(result, f)


if __name__ == "__main__":
    main()
