"""``solve``: scenario -> transcribed NLP -> augmented-Lagrangian Gauss-Newton -> Solution."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxdetumble import nlp as _nlp
from jaxdetumble.dynamics import disturbance
from jaxdetumble.solution import Solution, SolveStats
from jaxdetumble.solver import SolverOptions, run
from jaxdetumble.status import Status
from jaxdetumble.transcription import get_transcription


def check_solve_args(scenario, method, nodes, attitude="euler"):
    """ValueError for an unknown method or attitude, a bad node count, bounds excluding
    v(T) = 0, or a scenario the attitude form cannot represent."""
    tr = get_transcription(method, attitude)  # ValueError for an unknown method or attitude
    if not isinstance(nodes, int) or isinstance(nodes, bool) or nodes < 2:
        raise ValueError(f"nodes={nodes!r} must be an integer >= 2 (the number of intervals)")
    if not hasattr(scenario, "x_lower"):
        raise ValueError(f"scenario={scenario!r} is not a Scenario (see jaxdetumble.load_scenario)")
    box_lo = jnp.concatenate([scenario.x_lower, scenario.u_lower])
    box_hi = jnp.concatenate([scenario.x_upper, scenario.u_upper])
    _nlp._check_final_condition(box_lo, box_hi)
    tr.form.check(scenario)


def solve(scenario, method: str = "trapezoidal", nodes: int = 50,
          options: SolverOptions | None = None, attitude: str = "euler") -> Solution:
    """Solve the detumbling problem of ``scenario`` (paper eq. 13).

    ``method``: ``"trapezoidal"`` (canonical), ``"hermite-simpson"`` or ``"multiple-shooting"``;
    ``nodes``: the number N of uniform intervals (N + 1 nodes); ``attitude``: ``"euler"`` (the
    paper's z-y-x angles) or ``"quaternion"`` (singularity-free, see :mod:`jaxdetumble.attitude`
    for how the scenario's attitude and rate bounds map). Jitted and cached per (method, nodes,
    options, attitude, fixed/free T); works under ``jit`` and ``vmap`` over scenarios.
    """
    check_solve_args(scenario, method, nodes, attitude)
    return _solve(scenario, method, nodes, options or SolverOptions(), attitude)


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4))
def _solve(scenario, method, nodes, options, attitude="euler"):
    problem = _nlp.build_nlp(scenario, method, nodes, attitude)
    Z0, zT0 = _nlp.initial_guess(problem, scenario)
    state = run(problem, Z0, zT0, options)
    return solution_from_state(problem, scenario, state)


def solution_from_state(problem, scenario, state) -> Solution:
    """The public :class:`Solution` of a final :class:`SolverState` (traceable, vmappable)."""
    W, T = problem.unscale(state.Z.z, state.T.z)
    tr, model = problem.transcription, problem.model
    X, U = tr.states(W), tr.controls(W)  # X in the attitude form's layout
    Fdis = jax.vmap(disturbance)(X, U)
    cost = _nlp.objective_unnormalised(problem, state.Z.z, state.T.z)
    # First-order multiplier estimate at the returned point (the one its stationarity measures).
    _, c_scaled = _nlp.scaled_residuals(problem, state.Z.z, state.T.z)
    lam = state.lam + state.rho * c_scaled
    lo, hi = problem.lower * problem.scale[None], problem.upper * problem.scale[None]
    T_lo, T_hi = problem.T_lower * problem.T_scale, problem.T_upper * problem.T_scale
    bound_violation = jnp.maximum(
        jnp.max(jnp.maximum(lo - W, W - hi)), jnp.maximum(T_lo - T, T - T_hi))
    stats = SolveStats(
        gn_iterations=state.steps, outer_iterations=state.outer, max_defect=state.max_defect,
        max_bound_violation=jnp.maximum(bound_violation, 0.0), stationarity=state.kkt_error,
        penalty=state.rho, barrier=state.beta)
    return Solution(
        t=jnp.linspace(0.0, 1.0, problem.nodes + 1) * T, T=T,
        states=tr.form.euler_states(X, model), controls=U, disturbance=Fdis, cost=cost, status=state.status,
        converged=state.status == int(Status.CONVERGED), stats=stats,
        multipliers=lam * problem.cost_scale / problem.defect_scale[None],
        bound_multipliers=tr.states_controls_dual(
            (state.Z.zl - state.Z.zu) * problem.cost_scale / problem.scale[None]),
        scenario=scenario,
        quaternions=tr.form.quaternions(X, model),
        angular_velocity=tr.form.angular_velocities(X, model),
        method=tr.name, attitude=tr.form.name)
