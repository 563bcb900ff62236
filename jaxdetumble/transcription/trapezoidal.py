"""Trapezoidal collocation, the canonical transcription of SCENARIO.md.

Defects ``x[k+1] - x[k] - h/2 (xdot[k] + xdot[k+1]) = 0``, controls at the nodes, and the cost
``w2 * sum_k h/2 (L[k] + L[k+1])`` with ``L = F_dis^T F_dis`` (paper eq. 12-13), written as
``0.5 |r_k|^2`` with ``r_k = sqrt(w2 h) [F_dis[k], F_dis[k+1]]``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxdetumble.dynamics import disturbance, disturbance_jacobian
from jaxdetumble.local_model import NodeModel
from jaxdetumble.transcription.base import Model, Transcription, dis


@dataclasses.dataclass(frozen=True)
class Trapezoidal(Transcription):
    name: str = "trapezoidal"

    def _node(self, model: Model, w):
        x, u = w[:self.state_dim], w[self.state_dim:self.node_dim]
        return self.xdot(model, x, u), dis(x, u)

    def interval(self, wk, wk1, h, model: Model):
        s, n = self.state_dim, self.node_dim
        xk, uk = wk[:s], wk[s:n]
        xk1, uk1 = wk1[:s], wk1[s:n]
        defect = xk1 - xk - 0.5 * h * (self.xdot(model, xk, uk) + self.xdot(model, xk1, uk1))
        r = jnp.sqrt(model.w2 * h) * jnp.concatenate([dis(xk, uk), dis(xk1, uk1)])
        return r, defect

    def residuals(self, W, T, nodes: int, model: Model):
        """Node-wise: each node's dynamics and disturbance evaluated once."""
        h = T / nodes
        F, Fd = jax.vmap(lambda w: self._node(model, w))(W)
        X = W[:, :self.state_dim]
        c = X[1:] - X[:-1] - 0.5 * h * (F[:-1] + F[1:])
        r = jnp.sqrt(model.w2 * h) * jnp.concatenate([Fd[:-1], Fd[1:]], axis=1)
        return r, c

    def local_model(self, W, T, nodes: int, model: Model, scale, T_scale, defect_scale,
                    cost_scale):
        """Node-wise: each node's dynamics and disturbance are differentiated once (the
        interval Jacobians are never formed; :class:`~jaxdetumble.local_model.NodeModel`)."""
        h = T / nodes
        X, U = W[:, :self.state_dim], W[:, self.state_dim:self.node_dim]
        F, JF = jax.vmap(lambda x, u: self.form.state_derivative_jacobian(x, u, model))(X, U)
        Fd, JD = jax.vmap(disturbance)(X, U), jax.vmap(disturbance_jacobian)(X, U)
        col, row = scale[None, None], 1.0 / defect_scale[None, :, None]
        E = jnp.eye(self.state_dim, self.node_dim, dtype=W.dtype)[None]
        k = jnp.sqrt(model.w2 * h / cost_scale)
        rd = k * Fd
        return NodeModel(
            rd=rd, Jd=k * JD * col, rT=(0.5 * T_scale / T) * rd,
            mult=jnp.full(nodes + 1, 2.0, W.dtype).at[0].set(1.0).at[-1].set(1.0),
            c=(X[1:] - X[:-1] - 0.5 * h * (F[:-1] + F[1:])) / defect_scale[None],
            A=(-E - 0.5 * h * JF[:-1]) * col * row, B=(E - 0.5 * h * JF[1:]) * col * row,
            t=(-0.5 / nodes) * (F[:-1] + F[1:]) * T_scale / defect_scale[None])

    def curvature(self, W, T, nodes: int, model: Model, scale, T_scale, defect_scale, cost_scale, lam):
        """The second-order terms of the exact Hessian of ``0.5 |r|^2 + lam^T c`` that
        Gauss-Newton drops, ``r^T d2r + lam^T d2c``, in the scaled variables of
        :mod:`jaxdetumble.local_model` (``lam`` (N, n_c) in its units), as block-tridiagonal
        ``D, O, e, corner``. Node-wise: the defects are linear in the states but for
        ``-h/2 (f_k + f_{k+1})`` and each residual belongs to one node, so the terms are the
        Hessians of one function of ``[z_j, zT]`` a node (``O`` is zero): the same matrix as
        the interval-wise Hessians (``solver._curvature``) at a fraction of their cost."""
        n = self.node_dim
        h = T / nodes
        rd_now = jnp.sqrt(model.w2 * h / cost_scale) * jax.vmap(lambda w: self._node(model, w)[1])(W)
        mult = jnp.full(nodes + 1, 2.0, W.dtype).at[0].set(1.0).at[-1].set(1.0)
        pad = jnp.zeros((1, lam.shape[1]), lam.dtype)
        mu = (jnp.concatenate([pad, lam]) + jnp.concatenate([lam, pad])) / defect_scale[None]

        def node(y, r_j, mu_j, m_j):
            w, Tn = y[:n] * scale, y[n] * T_scale
            hn = Tn / nodes
            F, Fd = self._node(model, w)
            rd = jnp.sqrt(model.w2 * hn / cost_scale) * Fd
            return m_j * jnp.vdot(r_j, rd) - 0.5 * hn * jnp.vdot(mu_j, F)

        y = jnp.concatenate([W / scale[None], jnp.broadcast_to(T / T_scale, (nodes + 1, 1))], axis=1)
        H = jax.vmap(jax.hessian(node))(y, rd_now, mu, mult)
        D, e = H[:, :n, :n], H[:, :n, n]
        return D, jnp.zeros((nodes, n, n), W.dtype), e, jnp.sum(H[:, n, n])
