"""The block-tridiagonal Cholesky solve as one fused kernel (Pallas), one GPU thread a problem.

``linear_solver="fused"`` (:func:`fused_solve`, under ``vmap``). The same recursion as
:func:`jaxdetumble.banded.cholesky` / :func:`~jaxdetumble.banded.cho_solve`,

    S_k = D_k - M_k M_k^T,  L_k L_k^T = S_k,  M_{k+1} = O_k^T L_k^-T   (M_k = L[k, k-1]),
    y_k = L_k^-1 (r_k - M_k y_{k-1}),  x_k = L_k^-T (y_k - M_{k+1}^T x_{k+1}),

but written as one Pallas kernel with the batch as the vector-lane axis: every block entry is a
vector over ``TILE`` problems (one GPU thread each), every 18 x 18 factorisation, triangular solve
and product is unrolled into scalar arithmetic, and the ``n`` blocks are two loops inside the
kernel. A solve is then one kernel launch that reads ``D``, ``O`` and ``r`` once (and its own
factors once more), where the scan solve launches a few library kernels for each of its ``3 n``
dependent steps (on the H200 that latency, not arithmetic, is most of a narrow solver step;
benchmarks/RESULTS.md). On the GPU the kernel is compiled by Triton; elsewhere it runs in
Pallas's interpreter (correct, slow: for tests; the CPU default stays ``"scan"``).

A failed factorisation (not positive definite) gives non-finite entries, as in ``banded``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

TILE = 32  # problems per kernel instance: one warp, one thread a problem


def _chol(S, b, rsqrt):
    """Cholesky of the lower triangle ``S[(i, j)]`` (i >= j) of a b x b block whose entries are
    lane vectors: ``(L, inv)`` with ``inv[j] = 1 / L[j, j]``."""
    L, inv = {}, []
    for j in range(b):
        d = S[(j, j)]
        for k in range(j):
            d = d - L[(j, k)] * L[(j, k)]
        r = rsqrt(d)  # NaN where S is not positive definite
        inv.append(r)
        L[(j, j)] = d * r
        for i in range(j + 1, b):
            v = S[(i, j)]
            for k in range(j):
                v = v - L[(i, k)] * L[(j, k)]
            L[(i, j)] = v * r
    return L, inv


def _forward(L, inv, v, b):
    """L^-1 v for a lane-vector column ``v`` (list of b)."""
    out = []
    for i in range(b):
        a = v[i]
        for k in range(i):
            a = a - L[(i, k)] * out[k]
        out.append(a * inv[i])
    return out


def _backward(L, inv, v, b):
    """L^-T v."""
    out = [None] * b
    for i in reversed(range(b)):
        a = v[i]
        for k in range(i + 1, b):
            a = a - L[(k, i)] * out[k]
        out[i] = a * inv[i]
    return out


class _Tile:
    """``ref[k, i, j, :]`` of a ref whose blocks carry a leading tile index."""

    def __init__(self, ref, tile):
        self.ref, self.tile, self.shape, self.dtype = ref, tile, ref.shape[len(tile):], ref.dtype

    def __getitem__(self, idx):
        return self.ref[self.tile + idx]

    def __setitem__(self, idx, value):
        self.ref[self.tile + idx] = value


def _kernel(D_ref, O_ref, R_ref, X_ref, Ld_ref, Ls_ref, *, n, b, m, fori=lax.fori_loop,
            rsqrt=lax.rsqrt, zeros=jnp.zeros, tile=()):
    """One lane tile. D (n, b, b, T), O (n, b, b, T) (zero past the last block), R and X
    (n, b, m, T); the factors go to Ld (n, b, b, T) (lower triangle) and Ls (n + 1, b, b, T)
    (``Ls[k] = L[k, k-1]``, zero for k = 0 and k = n). ``tile``: the index of the tile in front of
    these (``(0,)`` for the kernel's (1, ...) blocks). ``fori``, ``rsqrt``, ``zeros`` are
    replaceable so that tests can run the kernel on numpy arrays (:func:`reference_solve`)."""
    D_ref, O_ref, R_ref, X_ref, Ld_ref, Ls_ref = (_Tile(r, tile) for r in (D_ref, O_ref, R_ref, X_ref, Ld_ref, Ls_ref))
    zero = zeros(X_ref.shape[-1:], X_ref.dtype)
    for i in range(b):
        for j in range(b):
            Ls_ref[0, i, j, :] = zero

    def forward(k, y_prev):
        M = [[Ls_ref[k, i, j, :] for j in range(b)] for i in range(b)]
        S = {}
        for i in range(b):
            for j in range(i + 1):
                s = D_ref[k, i, j, :]
                for q in range(b):
                    s = s - M[i][q] * M[j][q]
                S[(i, j)] = s
        L, inv = _chol(S, b, rsqrt)
        for (i, j), v in L.items():
            Ld_ref[k, i, j, :] = v
        y = []
        for c in range(m):
            rhs = []
            for i in range(b):
                a = R_ref[k, i, c, :]
                for q in range(b):
                    a = a - M[i][q] * y_prev[q * m + c]
                rhs.append(a)
            y.append(_forward(L, inv, rhs, b))
        for c in range(m):
            for i in range(b):
                X_ref[k, i, c, :] = y[c][i]
        # M_{k+1} = O_k^T L_k^-T: row i of it is L_k^-1 (column i of O_k)
        for i in range(b):
            row = _forward(L, inv, [O_ref[k, q, i, :] for q in range(b)], b)
            for j in range(b):
                Ls_ref[k + 1, i, j, :] = row[j]
        return tuple(y[c][i] for i in range(b) for c in range(m))

    fori(0, n, forward, tuple(zero for _ in range(b * m)))

    def backward(kk, x_next):
        k = n - 1 - kk
        L = {(i, j): Ld_ref[k, i, j, :] for i in range(b) for j in range(i + 1)}
        inv = [1.0 / L[(j, j)] for j in range(b)]
        x = []
        for c in range(m):
            v = []
            for i in range(b):
                a = X_ref[k, i, c, :]
                for q in range(b):  # - (M_{k+1}^T x_{k+1})_i
                    a = a - Ls_ref[k + 1, q, i, :] * x_next[q * m + c]
                v.append(a)
            x.append(_backward(L, inv, v, b))
        for c in range(m):
            for i in range(b):
                X_ref[k, i, c, :] = x[c][i]
        return tuple(x[c][i] for i in range(b) for c in range(m))

    fori(0, n, backward, tuple(zero for _ in range(b * m)))


def lane_kernel_solve(D, O, R, interpret=None):
    """Solve H X = R for a batch, lanes last: D (n, b, b, W), O (n - 1, b, b, W),
    R (n, b, m, W) -> X (n, b, m, W).

    ``interpret=None`` (the default): the Triton kernel where the computation runs on an NVIDIA
    GPU, the scan solve of :mod:`jaxdetumble.banded` elsewhere (chosen when lowering, by
    ``lax.platform_dependent``); ``True``: the kernel in Pallas's interpreter (tests, small b
    only: it unrolls the whole kernel); ``False``: the Triton kernel."""
    if interpret is None:
        if jax.default_backend() != "gpu":  # no GPU here: do not even trace the kernel
            return _scan_solve(D, O, R)
        return lax.platform_dependent(D, O, R, cuda=functools.partial(_pallas_solve, interpret=False),
                                      default=_scan_solve)
    return _pallas_solve(D, O, R, interpret)


def _scan_solve(D, O, R):
    from jaxdetumble.banded import cho_solve, cholesky

    first = lambda a: jnp.moveaxis(a, -1, 0)
    X = jax.vmap(lambda D, O, R: cho_solve(cholesky(D, O), R))(first(D), first(O), first(R))
    return jnp.moveaxis(X, 0, -1)


def _pallas_solve(D, O, R, interpret):
    """The kernel over tiles of ``TILE`` lanes, each tile's arrays contiguous: (G, n, b, b, TILE)
    blocks, so that the kernel's code is the same whatever the batch width."""
    from jax.experimental import pallas as pl

    n, b, _, W = D.shape
    m = R.shape[2]
    pad = -W % TILE
    if pad:  # padding lanes: identity systems
        eye = jnp.broadcast_to(jnp.eye(b, dtype=D.dtype)[None, :, :, None], (n, b, b, pad))
        D = jnp.concatenate([D, eye], axis=-1)
        O = jnp.concatenate([O, jnp.zeros(O.shape[:-1] + (pad,), O.dtype)], axis=-1)
        R = jnp.concatenate([R, jnp.zeros(R.shape[:-1] + (pad,), R.dtype)], axis=-1)
    O = jnp.concatenate([O, jnp.zeros((1,) + O.shape[1:], O.dtype)])  # O_{n-1} = 0
    G = (W + pad) // TILE
    tiles = lambda a: jnp.moveaxis(a.reshape(a.shape[:-1] + (G, TILE)), -2, 0)
    spec = lambda *shape: pl.BlockSpec((1,) + shape + (TILE,), lambda g: (g,) + (0,) * (len(shape) + 1))
    out = lambda *shape: jax.ShapeDtypeStruct((G,) + shape + (TILE,), D.dtype)
    kwargs = {}
    if not interpret:
        from jax.experimental.pallas import triton as plt
        kwargs["compiler_params"] = plt.CompilerParams(num_warps=TILE // 32, num_stages=1)
    X, _, _ = pl.pallas_call(
        functools.partial(_kernel, n=n, b=b, m=m, tile=(0,)),
        out_shape=(out(n, b, m), out(n, b, b), out(n + 1, b, b)),
        grid=(G,),
        in_specs=[spec(n, b, b), spec(n, b, b), spec(n, b, m)],
        out_specs=(spec(n, b, m), spec(n, b, b), spec(n + 1, b, b)),
        interpret=interpret, name="block_tridiagonal_cholesky_solve", **kwargs,
    )(tiles(D), tiles(O), tiles(R))
    return jnp.moveaxis(X, 0, -2).reshape(n, b, m, G * TILE)[..., :W]


@jax.custom_batching.custom_vmap
def fused_solve(D, O, R):
    """``"fused"``: H X = R (D (n, b, b), O (n - 1, b, b), R (n, b, m)) by the fused kernel;
    under ``vmap`` the batch is its lane axis (one problem alone is a batch of one)."""
    X = lane_kernel_solve(D[..., None], O[..., None], R[..., None])
    return X[..., 0]


@fused_solve.def_vmap
def _fused_vmap(axis_size, in_batched, D, O, R):
    last = lambda a, b: jnp.moveaxis(a, 0, -1) if b else jnp.broadcast_to(a[..., None], a.shape + (axis_size,))
    X = lane_kernel_solve(*(last(a, b) for a, b in zip((D, O, R), in_batched)))
    return jnp.moveaxis(X, -1, 0), True


def reference_solve(D, O, R):
    """The kernel's arithmetic run eagerly on numpy arrays (Python loops for the kernel's loops):
    the same lanes-last arguments as :func:`lane_kernel_solve`, one tile of any width. For
    tests, which check it against dense solves without a GPU and without the interpreter."""
    import numpy as np

    n, b, _, W = D.shape
    m = R.shape[2]
    O = np.concatenate([O, np.zeros((1,) + O.shape[1:])])
    X, Ld, Ls = np.zeros((n, b, m, W)), np.zeros((n, b, b, W)), np.zeros((n + 1, b, b, W))

    def fori(lo, hi, body, carry):
        for k in range(lo, hi):
            carry = body(k, carry)
        return carry

    with np.errstate(invalid="ignore", divide="ignore"):
        _kernel(np.asarray(D), O, np.asarray(R), X, Ld, Ls, n=n, b=b, m=m, fori=fori,
                rsqrt=lambda d: 1.0 / np.sqrt(d), zeros=np.zeros)
    return X
