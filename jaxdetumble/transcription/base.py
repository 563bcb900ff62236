"""The interface every transcription implements (see the package docstring)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxdetumble.dynamics import CONTROL_DIM, STATE_DIM, disturbance, state_derivative

NODE_DIM = STATE_DIM + CONTROL_DIM  # [x (12), u (6)]


class Model(NamedTuple):
    """The physical parameters an interval function needs (arrays; vmappable)."""

    mass: jax.Array
    inertia: jax.Array
    w2: jax.Array


def xdot(model: Model, x, u):
    return state_derivative(x, u, model.mass, model.inertia)


def dis(x, u):
    return disturbance(x, u)


@dataclasses.dataclass(frozen=True)
class Transcription:
    """Base class. Subclasses set ``name`` and ``block_size`` and implement ``interval``.

    A node block starts with the node's state and control ``[x_k (12), u_k (6)]``; a
    transcription may append extra variables (Hermite-Simpson: the interval's midpoint).
    ``own_defects``: how many leading defects of interval k constrain block k's own extra
    variables (Hermite-Simpson: the midpoint defects); the others determine block k + 1. The
    implicit derivatives (:mod:`jaxdetumble.implicit`) order their KKT system by it.
    """

    name: str = "base"
    block_size: int = NODE_DIM
    own_defects: int = 0

    def interval(self, wk, wk1, h, model: Model):
        raise NotImplementedError

    def residuals(self, W, T, nodes: int, model: Model):
        """``(r, c)`` of every interval (N, m), physical units (vmapped :meth:`interval`)."""
        h = T / nodes
        return jax.vmap(lambda a, b: self.interval(a, b, h, model))(W[:-1], W[1:])

    def linearize(self, W, T, nodes: int, model: Model):
        """``(r, c, Jr, Jc)`` of every interval, Jacobians with respect to
        ``y_k = [w_k, w_{k+1}, T]`` (N, m, 2 b + 1), physical units. This default differentiates
        :meth:`interval` (forward mode); a subclass may give a cheaper equivalent."""
        b = self.block_size

        def f(y):
            return self.interval(y[:b], y[b:2 * b], y[2 * b] / nodes, model)

        y = jnp.concatenate([W[:-1], W[1:], jnp.broadcast_to(T, (nodes, 1))], axis=1)
        (r, c), (Jr, Jc) = jax.vmap(lambda yk: (f(yk), jax.jacfwd(f)(yk)))(y)
        return r, c, Jr, Jc

    def states(self, W):
        return W[:, :STATE_DIM]

    def controls(self, W):
        return W[:, STATE_DIM:NODE_DIM]

    def states_controls_dual(self, V):
        """The ``[x_k, u_k]`` columns (N + 1, 18) of a per-block array."""
        return V[:, :NODE_DIM]

    def node_bounds(self, box_lo, box_hi, lo, hi):
        """Per-block bounds from the box ``box_lo, box_hi`` (18,) on ``[x, u]`` and the node
        bounds ``lo, hi`` (N + 1, 18), which also hold the boundary conditions."""
        return lo, hi

    def from_nodes(self, X, U, h, model: Model):
        """A block layout ``W`` (N + 1, block_size) from node states and controls."""
        return jnp.concatenate([X, U], axis=1)

    def scale(self, node_scale):
        """Variable scale per block entry from the scale (18,) of ``[x, u]``."""
        return node_scale
