"""Direct multiple shooting with RK4.

Controls are linear between nodes (first-order hold). Interval k is integrated from ``x_k`` by
``substeps`` classical RK4 steps; the defect is ``x_{k+1} - x_end``. The cost is Simpson's rule
on the sub-step grid (``substeps`` even), so it converges at the integrator's order.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from jax import lax

from jaxdetumble.transcription.base import Model, Transcription, dis


@dataclasses.dataclass(frozen=True)
class MultipleShooting(Transcription):
    name: str = "multiple-shooting"
    substeps: int = 4

    def __post_init__(self):
        if self.substeps < 2 or self.substeps % 2:
            raise ValueError(f"substeps={self.substeps!r} must be an even integer >= 2")

    def interval(self, wk, wk1, h, model: Model):
        sd, n = self.state_dim, self.node_dim
        xk, uk = wk[:sd], wk[sd:n]
        xk1, uk1 = wk1[:sd], wk1[sd:n]
        m = self.substeps
        dt = h / m

        def u_at(s):  # s in [0, 1] along the interval
            return (1.0 - s) * uk + s * uk1

        def rk4(x, j):
            s0 = j / m
            f = lambda x, s: self.xdot(model, x, u_at(s))
            k1 = f(x, s0)
            k2 = f(x + 0.5 * dt * k1, s0 + 0.5 / m)
            k3 = f(x + 0.5 * dt * k2, s0 + 0.5 / m)
            k4 = f(x + dt * k3, s0 + 1.0 / m)
            x1 = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            return x1, x1

        x_end, xs = lax.scan(rk4, xk, jnp.arange(m, dtype=wk.dtype))
        grid = jnp.concatenate([xk[None], xs])
        s = jnp.arange(m + 1, dtype=wk.dtype) / m
        F = jnp.stack([dis(grid[j], u_at(s[j])) for j in range(m + 1)])
        # Simpson weights 1, 4, 2, 4, ..., 4, 1 (times dt / 3).
        simpson = jnp.array([1.0] + [4.0 if j % 2 else 2.0 for j in range(1, m)] + [1.0])
        r = jnp.sqrt(2.0 * model.w2 * dt / 3.0 * simpson)[:, None] * F
        return r.ravel(), xk1 - x_end
