"""``solve``: scenario -> transcribed NLP -> augmented-Lagrangian Gauss-Newton -> Solution."""

from __future__ import annotations

import dataclasses
import functools
import numbers

import jax
import jax.numpy as jnp
import numpy as np

from jaxdetumble import implicit as _implicit
from jaxdetumble import nlp as _nlp
from jaxdetumble.dynamics import disturbance
from jaxdetumble.scenario import traced
from jaxdetumble.solution import Solution, SolveStats
from jaxdetumble.solver import SolverOptions, default_options, keeps_fallback, needs_fallback, run
from jaxdetumble.status import Status
from jaxdetumble.transcription import get_transcription


def check_solve_args(scenario, method, nodes, attitude="euler"):
    """ValueError for an unknown method or attitude, a bad node count, bounds excluding
    v(T) = 0, or a scenario the attitude form cannot represent (a batched scenario's fields
    with a leading axis: every element, see ``batch.Problems.bounds_view``)."""
    tr = get_transcription(method, attitude)  # ValueError for an unknown method or attitude
    if not isinstance(nodes, numbers.Integral) or isinstance(nodes, bool) or nodes < 2:
        raise ValueError(f"nodes={nodes!r} must be an integer >= 2 (the number of intervals)")
    if not hasattr(scenario, "x_lower"):
        raise ValueError(f"scenario={scenario!r} is not a Scenario (see jaxdetumble.load_scenario)")
    bounds = (scenario.x_lower, scenario.u_lower, scenario.x_upper, scenario.u_upper)
    if not traced(bounds):  # numpy: cheap, and concrete bounds are checked under jit too
        lo_x, lo_u, hi_x, hi_u = (np.asarray(b) for b in bounds)
        _nlp._check_final_condition(np.concatenate([lo_x, lo_u], axis=-1), np.concatenate([hi_x, hi_u], axis=-1))
    tr.form.check(scenario)


def solve(scenario, method: str = "trapezoidal", nodes: int = 50,
          options: SolverOptions | None = None, attitude: str = "euler") -> Solution:
    """Solve the detumbling problem of ``scenario`` (paper eq. 13).

    ``method``: ``"trapezoidal"`` (canonical), ``"hermite-simpson"`` or ``"multiple-shooting"``;
    ``nodes``: the number N of uniform intervals (N + 1 nodes); ``attitude``: ``"euler"`` (the
    paper's z-y-x angles) or ``"quaternion"`` (singularity-free, see :mod:`jaxdetumble.attitude`
    for how the scenario's attitude and rate bounds map). Jitted and cached per (method, nodes,
    options, attitude, fixed/free T); works under ``jit`` and ``vmap`` over scenarios.
    Differentiable (``jax.grad``, ``jvp``, ``jacfwd``, ``jacrev``) with respect to the
    scenario's array fields, by implicit differentiation of the optimality conditions
    (:mod:`jaxdetumble.implicit`); NaN derivatives when the solve did not converge.
    """
    check_solve_args(scenario, method, nodes, attitude)
    nodes = int(nodes)
    options = options or default_options()  # the SQP's GPU settings on a GPU
    if not traced(scenario):  # nothing can be differentiated: skip the custom_jvp dispatch
        sol = _solve(scenario, method, nodes, options, attitude)[0]
        second = options.fallback_options
        if (second is not None and not traced(sol.status)
                and needs_fallback(sol.status, sol.stats.curvature)):
            sol = fallback_result(sol, _solve(scenario, method, nodes, second, attitude)[0])
        return sol
    return _solve_differentiable(scenario, method, nodes, options, attitude)


def with_fallback(sol: Solution, first_steps) -> Solution:
    """``sol`` (a fallback solve's result) with ``stats.fallback`` set and ``first_steps`` (the
    first solve's ``gn_iterations``) added to its ``gn_iterations``: a fallen-back problem's
    steps count both solves."""
    flag = jnp.ones(jnp.shape(sol.stats.fallback), bool)
    steps = sol.stats.gn_iterations + first_steps
    return dataclasses.replace(sol, stats=dataclasses.replace(sol.stats, fallback=flag, gn_iterations=steps))


def fallback_result(first: Solution, again: Solution) -> Solution:
    """The Solution returned after a fallback solve (one problem, concrete): ``again`` marked
    (:func:`with_fallback`) where :func:`jaxdetumble.solver.keeps_fallback`, else ``first``."""
    if not keeps_fallback(first.status, again.status):
        return first
    return with_fallback(again, first.stats.gn_iterations)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2, 3, 4))
def _solve_differentiable(scenario, method, nodes, options, attitude):
    return _solve(scenario, method, nodes, options, attitude)[0]


@_solve_differentiable.defjvp
def _solve_jvp(method, nodes, options, attitude, primals, tangents):
    # The compiled solve (cached) gives the optimum; only the tangent map is traced anew.
    # Differentiating solution_from_state alone would give the same result (its implicit_point
    # carries the derivatives); this rule just keeps grad / jvp from recompiling the solver.
    _, problem, state = _solve_for_rule(primals[0], method, nodes, options, attitude)
    return _solution_jvp(problem, state, primals[0], tangents[0])


def _solve_for_rule(scenario, method, nodes, options, attitude):
    """``_solve`` from inside the JVP rule. With concrete values, through the ahead-of-time
    path: a jitted call made while ``grad`` linearises misses jit's executable cache and would
    recompile the solver, while ``lower().compile()`` finds the executable already built."""
    if traced(scenario):
        return _solve(scenario, method, nodes, options, attitude)
    return _solve.lower(scenario, method, nodes, options, attitude).compile()(scenario)


@jax.jit
def _solution_jvp(problem, state, scenario, tangent):
    return jax.jvp(lambda s: solution_from_state(problem, s, state), (scenario,), (tangent,))


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4))
def _solve(scenario, method, nodes, options, attitude="euler"):
    """``(Solution, NLP, final SolverState)``."""
    # The solver loop sees no tangents: derivatives come from implicit.implicit_point.
    fixed = jax.lax.stop_gradient(scenario)
    problem = _nlp.build_nlp(fixed, method, nodes, attitude)
    Z0, zT0 = _nlp.initial_guess(problem, fixed)
    state = run(problem, Z0, zT0, options)
    return solution_from_state(problem, scenario, state), problem, state


def _active_signs(problem, held):
    """-1 / +1 where a free variable is held on its lower / upper bound (int8, block layout)."""
    free = problem.upper > problem.lower
    sign = jnp.where(held.upper, 1, jnp.where(held.lower, -1, 0))
    return jnp.where(free, sign, 0).astype(jnp.int8)


def solution_from_state(problem, scenario, state) -> Solution:
    """The public :class:`Solution` of a final :class:`SolverState` (traceable, vmappable).

    Differentiable with respect to ``scenario`` by implicit differentiation of the optimality
    conditions (:mod:`jaxdetumble.implicit`); ``problem`` and ``state`` are constants."""
    problem, state = jax.lax.stop_gradient((problem, state))
    point, held = _implicit.kkt_point(problem, state)
    point = _implicit.implicit_point(problem, scenario, point, held, _implicit.converged(state))
    live = dataclasses.replace(problem, model=_nlp._model(scenario), w1=jnp.asarray(scenario.w1))
    W, T = problem.unscale(point.Z, point.zT)
    tr = problem.transcription
    X, U = tr.states(W), tr.controls(W)  # X in the attitude form's layout
    Fdis = jax.vmap(disturbance)(X, U)
    cost = _nlp.objective_unnormalised(live, point.Z, point.zT)
    W0, T0 = problem.unscale(state.Z.z, state.T.z)
    lo, hi = problem.lower * problem.scale[None], problem.upper * problem.scale[None]
    T_lo, T_hi = problem.T_lower * problem.T_scale, problem.T_upper * problem.T_scale
    bound_violation = jnp.maximum(
        jnp.max(jnp.maximum(lo - W0, W0 - hi)), jnp.maximum(T_lo - T0, T0 - T_hi))
    stats = SolveStats(
        gn_iterations=state.steps, outer_iterations=state.outer, max_defect=state.max_defect,
        max_bound_violation=jnp.maximum(bound_violation, 0.0), stationarity=state.kkt_error,
        penalty=state.rho, barrier=state.beta, curvature=_nlp.objective_curvature(problem),
        fallback=jnp.zeros((), bool))
    model = live.model
    return Solution(
        t=jnp.linspace(0.0, 1.0, problem.nodes + 1) * T, T=T,
        states=tr.form.euler_states(X, model), controls=U, disturbance=Fdis, cost=cost,
        status=state.status, converged=state.status == int(Status.CONVERGED), stats=stats,
        multipliers=point.lam * problem.cost_scale / problem.defect_scale[None],
        bound_multipliers=tr.states_controls_dual(point.nu * problem.cost_scale / problem.scale[None]),
        active_bounds=tr.states_controls_dual(_active_signs(problem, held)),
        scenario=scenario,
        quaternions=tr.form.quaternions(X, model),
        angular_velocity=tr.form.angular_velocities(X, model),
        method=tr.name, attitude=tr.form.name)
