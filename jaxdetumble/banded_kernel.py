"""The block-tridiagonal Cholesky solve as one fused kernel (Pallas), one GPU thread a problem.

``linear_solver="fused"`` (:func:`fused_solve`, under ``vmap``). The same recursion as
:func:`jaxdetumble.banded.cholesky` / :func:`~jaxdetumble.banded.cho_solve`,

    S_k = D_k - M_k M_k^T,  L_k L_k^T = S_k,  M_{k+1} = O_k^T L_k^-T   (M_k = L[k, k-1]),
    y_k = L_k^-1 (r_k - M_k y_{k-1}),  x_k = L_k^-T (y_k - M_{k+1}^T x_{k+1}),

but written as one Pallas kernel with the batch as the vector-lane axis: every block entry is a
vector over ``TILE`` problems (one GPU thread each), and the blocks, their rows and columns are
loops inside the kernel (the factors kept in place in global memory, which each thread reads
back only for its own lane). A solve is then one kernel launch that reads ``D``, ``O`` and ``r``
once (and its own factors), where the scan solve launches a few library kernels for each of its
``3 n`` dependent steps (on the H200 that latency, not arithmetic, is most of a narrow solver
step; benchmarks/RESULTS.md). On an NVIDIA GPU the kernel is compiled by Triton
(``benchmarks/kernel_compile.py`` compiles it without a GPU); elsewhere ``"fused"`` is the scan
solve. Tests run the kernel's arithmetic on numpy (:func:`reference_solve`) and the kernel in
Pallas's interpreter at small block sizes.

A failed factorisation (not positive definite) gives non-finite entries, as in ``banded``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

TILE = 32  # problems per kernel instance: one warp, one thread a problem


class _Tile:
    """``ref[k, i, j, :]`` of a ref whose blocks carry a leading tile index."""

    def __init__(self, ref, tile):
        self.ref, self.tile, self.shape, self.dtype = ref, tile, ref.shape[len(tile):], ref.dtype

    def __getitem__(self, idx):
        return self.ref[self.tile + idx]

    def __setitem__(self, idx, value):
        self.ref[self.tile + idx] = value


def _kernel(D_ref, O_ref, R_ref, X_ref, Ld_ref, Ls_ref, *, n, b, m, fori=lax.fori_loop,
            rsqrt=lax.rsqrt, zeros=jnp.zeros, where=jnp.where, tile=()):
    """One lane tile. D (n, b, b, T), O (n, b, b, T) (zero past the last block), R and X
    (n, b, m, T); the factors go to Ld (n, b, b, T) (lower triangle) and Ls (n + 1, b, b, T)
    (``Ls[k] = L[k, k-1]``, zero for k = 0 and k = n). ``tile``: the index of the tile in front of
    these (``(0,)`` for the kernel's (1, ...) blocks). ``fori``, ``rsqrt``, ``zeros``, ``where``
    are replaceable so that tests can run the kernel on numpy arrays (:func:`reference_solve`).

    Every loop over a block index is a loop (``fori``), not unrolled: Triton's compile time grows
    much faster than the code (a fully unrolled 18 x 18 body did not compile in minutes), so the
    loop bodies are short, work in place in the factor arrays, and mask by index."""
    D_ref, O_ref, R_ref, X_ref, Ld_ref, Ls_ref = (_Tile(r, tile) for r in (D_ref, O_ref, R_ref, X_ref, Ld_ref, Ls_ref))
    zero = zeros(X_ref.shape[-1:], X_ref.dtype)

    def clear(i, carry):
        for j in range(b):
            Ls_ref[0, i, j, :] = zero
        for c in range(m):
            X_ref[0, i, c, :] = zero  # read as y_{-1} (times M_0 = 0) before it is written
        return carry

    fori(0, b, clear, 0)

    def substitute(L_at, ref, at, trans):
        """In place: v <- L^-1 v (``trans``: L^-T v) for the vector v whose entry i is
        ``ref[at(i)]``, L read by ``L_at(i, j)`` (lower triangle; i, j may be traced)."""
        def row(ii, carry):
            i = b - 1 - ii if trans else ii
            a = ref[at(i)]
            for q in range(b):
                Lq = L_at(q, i) if trans else L_at(i, q)
                a = a - where((q > i) if trans else (q < i), Lq * ref[at(q)], 0.0)
            ref[at(i)] = a / L_at(i, i)
            return carry

        fori(0, b, row, 0)

    def minus_product(k, init, M_at, src):
        """X[k, i, c] <- init(i, c) - sum_q M_at(i, q) X[src, q, c], row by row."""
        def row(i, carry):
            def acc(q, a):
                M_iq = M_at(i, q)
                return tuple(a[c] - M_iq * X_ref[src, q, c, :] for c in range(m))

            a = fori(0, b, acc, tuple(init(i, c) for c in range(m)))
            for c in range(m):
                X_ref[k, i, c, :] = a[c]
            return carry

        fori(0, b, row, 0)

    def forward(k, carry):
        k_prev = k - 1 + (k == 0)

        def s_row(i, carry):  # row i of S = D_k - M M^T (M = Ls[k]) into Ld[k]
            def acc(q, row):
                M_iq = Ls_ref[k, i, q, :]
                return tuple(s - M_iq * Ls_ref[k, j, q, :] for j, s in enumerate(row))

            row = fori(0, b, acc, tuple(D_ref[k, i, j, :] for j in range(b)))
            for j in range(b):
                Ld_ref[k, i, j, :] = row[j]
            return carry

        fori(0, b, s_row, 0)

        def cholesky_column(j, carry):  # right-looking, in place in Ld[k] (lower triangle)
            r = rsqrt(Ld_ref[k, j, j, :])  # NaN where S is not positive definite

            def scale(i, carry):
                v = Ld_ref[k, i, j, :]
                Ld_ref[k, i, j, :] = where(i >= j, v * r, v)
                return carry

            fori(0, b, scale, 0)

            def trailing(i, carry):  # row i: L[i, l] -= L[i, j] L[l, j] for j < l <= i
                L_ij = Ld_ref[k, i, j, :]
                for l in range(b):
                    a = Ld_ref[k, i, l, :]
                    Ld_ref[k, i, l, :] = where((l > j) & (l <= i), a - L_ij * Ld_ref[k, l, j, :], a)
                return carry

            fori(0, b, trailing, 0)
            return carry

        fori(0, b, cholesky_column, 0)
        L_at = lambda i, j: Ld_ref[k, i, j, :]
        # y_k = L_k^-1 (r_k - M_k y_{k-1}), in X[k]
        minus_product(k, lambda i, c: R_ref[k, i, c, :], lambda i, q: Ls_ref[k, i, q, :], k_prev)
        for c in range(m):
            substitute(L_at, X_ref, lambda i: (k, i, c, slice(None)), False)

        def next_m(i, carry):  # row i of M_{k+1} = O_k^T L_k^-T: L_k^-1 (column i of O_k)
            for q in range(b):
                Ls_ref[k + 1, i, q, :] = O_ref[k, q, i, :]
            substitute(L_at, Ls_ref, lambda p: (k + 1, i, p, slice(None)), False)
            return carry

        return fori(0, b, next_m, carry)

    fori(0, n, forward, 0)

    def backward(kk, carry):
        k = n - 1 - kk
        k_next = k + 1 - (k == n - 1)  # x_{k+1}, read times M_{k+1} (0 for the last block)

        # x_k = L_k^-T (y_k - M_{k+1}^T x_{k+1}), in place in X[k]
        minus_product(k, lambda i, c: X_ref[k, i, c, :], lambda i, q: Ls_ref[k + 1, q, i, :], k_next)
        for c in range(m):
            substitute(lambda i, j: Ld_ref[k, i, j, :], X_ref, lambda i: (k, i, c, slice(None)), True)
        return carry

    fori(0, n, backward, 0)


def lane_kernel_solve(D, O, R, interpret=None):
    """Solve H X = R for a batch, lanes last: D (n, b, b, W), O (n - 1, b, b, W),
    R (n, b, m, W) -> X (n, b, m, W).

    ``interpret=None`` (the default): the Triton kernel where the computation runs on an NVIDIA
    GPU, the scan solve of :mod:`jaxdetumble.banded` elsewhere (chosen when lowering, by
    ``lax.platform_dependent``); ``True``: the kernel in Pallas's interpreter (tests, at small
    block sizes: slow); ``False``: the Triton kernel."""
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
    from jaxdetumble.banded import lanes_last_vmap

    return lanes_last_vmap(lane_kernel_solve, axis_size, in_batched, D, O, R)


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
                rsqrt=lambda d: 1.0 / np.sqrt(d), zeros=np.zeros, where=np.where)
    return X
