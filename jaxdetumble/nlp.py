"""The transcribed NLP of one scenario: variable layout, bounds, scaling, residuals, Jacobians.

Decision variables (paper eq. 13, transcribed):
- ``W`` (N + 1, b): node blocks, ``b = transcription.block_size``; each starts with ``[x_k, u_k]``.
- ``T``: the detumbling time, a variable in ``T_bounds`` when the scenario's ``T`` is None.

Boundary conditions are bounds with ``lower == upper``: ``x_0 = x(t0)`` and ``v(T) = 0``,
``psidot(T) = 0``. Every other constraint is a defect ``c_k(w_k, w_{k+1}, T) = 0``.

The solver works on scaled variables ``z = w / s``, defects divided by their state's scale, with ``s`` half the width of each box bound
(so every box is about [-1, 1]) and on the objective divided by ``cost_scale`` (the cost of the
initial guess), so that penalties and tolerances mean the same for any scenario.
Objective: ``w1 T + 0.5 * sum_k |r_k|^2``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxdetumble.dynamics import CONTROL_DIM, P, PSI, PSIDOT, STATE_DIM, V, world_inertia
from jaxdetumble.rotations import rate_matrix, rate_matrix_dot
from jaxdetumble.transcription import Model, Transcription, get_transcription


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NLP:
    """One transcribed problem; arrays are leaves (vmappable), layout choices are static."""

    transcription: Transcription = dataclasses.field(metadata=dict(static=True))
    nodes: int = dataclasses.field(metadata=dict(static=True))  # N intervals, N + 1 nodes
    free_time: bool = dataclasses.field(metadata=dict(static=True))
    model: Model
    w1: jax.Array
    lower: jax.Array  # (N + 1, b), scaled
    upper: jax.Array  # (N + 1, b), scaled
    scale: jax.Array  # (b,)
    T_lower: jax.Array  # scaled
    T_upper: jax.Array
    T_scale: jax.Array
    cost_scale: jax.Array
    defect_scale: jax.Array  # (n_c,) state scale per defect row
    x0: jax.Array  # (12,)

    def unscale(self, Z, zT):
        return Z * self.scale[None], zT * self.T_scale


def _box(scenario):
    lo = jnp.concatenate([scenario.x_lower, scenario.u_lower])
    hi = jnp.concatenate([scenario.x_upper, scenario.u_upper])
    return lo, hi


def build_nlp(scenario, method: str = "trapezoidal", nodes: int = 50) -> NLP:
    """Transcribe ``scenario`` with ``method`` on ``nodes`` uniform intervals."""
    if not isinstance(nodes, int) or isinstance(nodes, bool) or nodes < 2:
        raise ValueError(f"nodes={nodes!r} must be an integer >= 2 (the number of intervals)")
    tr = get_transcription(method) if isinstance(method, str) else method
    box_lo, box_hi = _box(scenario)
    _check_final_condition(box_lo, box_hi)
    lo, hi, T_lo, T_hi = _bounds(scenario, tr, nodes)
    width = 0.5 * (box_hi - box_lo)
    scale = tr.scale(jnp.where(width > 0, width, 1.0))
    free = scenario.T is None
    T_scale = jnp.maximum(0.5 * (T_hi - T_lo), 0.5 * T_hi)
    model = _model(scenario)
    n_c = jax.eval_shape(lambda w: tr.interval(w, w, 1.0, model)[1], lo[0]).shape[0]
    defect_scale = jnp.tile(scale[:STATE_DIM], n_c // STATE_DIM)
    lo_s, hi_s = _scaled_bounds(lo, hi, scale)
    nlp = NLP(tr, nodes, free, model, jnp.asarray(scenario.w1), lo_s, hi_s, scale,
              T_lo / T_scale, T_hi / T_scale, T_scale, jnp.asarray(1.0), defect_scale, scenario.x0)
    Z, zT = initial_guess(nlp, scenario)
    cost0 = objective_unnormalised(nlp, Z, zT)
    return dataclasses.replace(nlp, cost_scale=jnp.maximum(cost0, 1e-12))


def with_parameters(nlp: NLP, scenario) -> NLP:
    """``nlp`` with every value that depends on ``scenario`` recomputed from it (model, ``w1``,
    bounds, boundary conditions, a fixed T) and the scales kept: the same NLP in the same
    scaled variables, now a function of the scenario (differentiable; see ``implicit.py``)."""
    lo, hi, T_lo, T_hi = _bounds(scenario, nlp.transcription, nlp.nodes)
    lo_s, hi_s = _scaled_bounds(lo, hi, nlp.scale)
    return dataclasses.replace(
        nlp, model=_model(scenario), w1=jnp.asarray(scenario.w1), lower=lo_s, upper=hi_s,
        T_lower=T_lo / nlp.T_scale, T_upper=T_hi / nlp.T_scale, x0=scenario.x0)


def _model(scenario) -> Model:
    return Model(jnp.asarray(scenario.mass), jnp.asarray(scenario.inertia), jnp.asarray(scenario.w2))


def _bounds(scenario, tr: Transcription, nodes: int):
    """Node bounds ``(lo, hi)`` (N + 1, b) in SI units, boundary conditions included
    (``x_0 = x(t0)``, ``v(T) = psidot(T) = 0``), and the bounds of T (equal when T is fixed)."""
    box_lo, box_hi = _box(scenario)
    x0 = scenario.x0
    lo = jnp.broadcast_to(box_lo, (nodes + 1, box_lo.size))
    hi = jnp.broadcast_to(box_hi, (nodes + 1, box_hi.size))
    lo, hi = lo.at[0, :STATE_DIM].set(x0), hi.at[0, :STATE_DIM].set(x0)
    final = jnp.r_[V.start:V.stop, PSIDOT.start:PSIDOT.stop]
    lo, hi = lo.at[-1, final].set(0.0), hi.at[-1, final].set(0.0)
    lo, hi = tr.node_bounds(box_lo, box_hi, lo, hi)
    if scenario.T is None:
        T_lo, T_hi = scenario.T_bounds[0], scenario.T_bounds[1]
    else:
        T_lo = T_hi = jnp.asarray(scenario.T, jnp.float64)
    return lo, hi, T_lo, T_hi


def _scaled_bounds(lo, hi, scale):
    # Fixed variables (lower == upper) must stay exactly fixed after scaling, whatever XLA fuses.
    lo_s = lo / scale[None]
    return lo_s, jnp.where(hi == lo, lo_s, hi / scale[None])


def _check_final_condition(box_lo, box_hi):
    """v(T) = 0 and psidot(T) = 0 must lie inside the velocity bounds (when values are concrete)."""
    if isinstance(box_lo, jax.core.Tracer) or isinstance(box_hi, jax.core.Tracer):
        return
    names = ["x_lower", "x_upper"]
    for i in list(range(V.start, V.stop)) + list(range(PSIDOT.start, PSIDOT.stop)):
        for name, val, bad in ((names[0], box_lo[i], box_lo[i] > 0), (names[1], box_hi[i], box_hi[i] < 0)):
            if bool(bad):
                raise ValueError(
                    f"{name}[{i}]={float(val)!r} excludes the final condition (velocity zero at T)"
                )


def initial_guess(nlp: NLP, scenario):
    """Scaled ``(Z, zT)``: every velocity decays linearly to zero, early enough to respect the
    position and attitude bounds; controls by inverse dynamics; all clipped to the bounds."""
    T = _guess_time(nlp, scenario)
    N = nlp.nodes
    t = jnp.linspace(0.0, 1.0, N + 1) * T
    x0 = nlp.x0
    box_lo, box_hi = _box(scenario)
    q0 = jnp.concatenate([x0[P], x0[PSI]])
    qd0 = jnp.concatenate([x0[V], x0[PSIDOT]])
    room = jnp.where(qd0 > 0, box_hi[:6] - q0, q0 - box_lo[:6])
    # Stop time per degree of freedom: the distance covered, qd0 * Ts / 2, stays in 90% of the room.
    Ts = jnp.clip(1.8 * room / jnp.maximum(jnp.abs(qd0), 1e-12), 1e-3 * T, T)[None]
    frac = jnp.clip(1.0 - t[:, None] / Ts, 0.0, 1.0)
    qd = qd0[None] * frac
    q = q0[None] + qd0[None] * (Ts - Ts * frac**2) / 2.0
    qdd = jnp.where(frac > 0, -qd0[None] / Ts, 0.0)
    X = jnp.concatenate([q[:, :3], q[:, 3:], qd[:, :3], qd[:, 3:]], 1)
    X = jnp.clip(X, box_lo[None, :STATE_DIM], box_hi[None, :STATE_DIM]).at[0].set(x0)

    def wrench(x, acc):
        m, I_b = nlp.model.mass, nlp.model.inertia
        psi, psidot = x[PSI], x[PSIDOT]
        N_ = rate_matrix(psi)
        omega = N_ @ psidot
        omegadot = rate_matrix_dot(psi, psidot) @ psidot + N_ @ acc[3:]
        I_w = world_inertia(psi, I_b)
        return jnp.concatenate([m * acc[:3], I_w @ omegadot + jnp.cross(omega, I_w @ omega)])

    U = jax.vmap(wrench)(X, qdd)
    U = jnp.clip(U, box_lo[None, STATE_DIM:], box_hi[None, STATE_DIM:])
    W = nlp.transcription.from_nodes(X, U, T / N, nlp.model)
    Z = jnp.clip(W / nlp.scale[None], nlp.lower, nlp.upper)
    return Z, jnp.clip(T / nlp.T_scale, nlp.T_lower, nlp.T_upper)


def _guess_time(nlp: NLP, scenario):
    """Fixed T, or for a free T the minimiser of w1 T + w2 |a|^2 / T, the cost of a constant
    wrench ``a / T`` that removes the initial momentum (clipped to ``T_bounds``)."""
    T_hi = nlp.T_upper * nlp.T_scale
    if not nlp.free_time:
        return T_hi
    x0, m = nlp.x0, nlp.model.mass
    omega0 = rate_matrix(x0[PSI]) @ x0[PSIDOT]
    lin = m * x0[V]
    ang = jnp.cross(x0[P], lin) + world_inertia(x0[PSI], nlp.model.inertia) @ omega0
    a2 = jnp.sum(lin**2) + jnp.sum(ang**2)
    T_star = jnp.sqrt(nlp.model.w2 * a2 / jnp.maximum(nlp.w1, 1e-300))
    T_lo = nlp.T_lower * nlp.T_scale
    return jnp.clip(jnp.where(nlp.w1 > 0, T_star, T_hi), T_lo, T_hi)


def _intervals(nlp: NLP, Z, zT):
    """``(r, c)`` of all N intervals at the scaled point (Z, zT), physical units."""
    W, T = nlp.unscale(Z, zT)
    return nlp.transcription.residuals(W, T, nlp.nodes, nlp.model)


def scaled_residuals(nlp: NLP, Z, zT):
    """``(r, c)`` as :func:`interval_fn` gives them, for all intervals at once."""
    r, c = _intervals(nlp, Z, zT)
    return r / jnp.sqrt(nlp.cost_scale), c / nlp.defect_scale[None]


def objective_unnormalised(nlp: NLP, Z, zT):
    r, _ = _intervals(nlp, Z, zT)
    return nlp.w1 * zT * nlp.T_scale + 0.5 * jnp.sum(r**2)


def interval_fn(nlp: NLP):
    """``y_k = [z_k, z_{k+1}, zT] -> (r_k, c_k)`` in scaled variables: normalised cost residuals
    and defects divided by the scale of their state component."""
    b = nlp.transcription.block_size

    def f(y):
        wk, wk1 = y[:b] * nlp.scale, y[b:2 * b] * nlp.scale
        T = y[2 * b] * nlp.T_scale
        r, c = nlp.transcription.interval(wk, wk1, T / nlp.nodes, nlp.model)
        return r / jnp.sqrt(nlp.cost_scale), c / nlp.defect_scale

    return f


def stack_intervals(Z, zT):
    """y (N, 2 b + 1): the variables each interval depends on."""
    N = Z.shape[0] - 1
    return jnp.concatenate([Z[:-1], Z[1:], jnp.broadcast_to(zT, (N, 1))], axis=1)


def linearize(nlp: NLP, Z, zT):
    """Scaled ``(r, c, Jr, Jc)`` per interval at (Z, zT), as :func:`interval_fn` would give them
    (Jacobians with respect to ``[z_k, z_{k+1}, zT]``)."""
    W, T = nlp.unscale(Z, zT)
    r, c, Jr, Jc = nlp.transcription.linearize(W, T, nlp.nodes, nlp.model)
    col = jnp.concatenate([nlp.scale, nlp.scale, nlp.T_scale[None]])
    rs = 1.0 / jnp.sqrt(nlp.cost_scale)
    return (r * rs, c / nlp.defect_scale[None], Jr * col[None, None] * rs,
            Jc * col[None, None] / nlp.defect_scale[None, :, None])
