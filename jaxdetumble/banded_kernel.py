"""The block-tridiagonal Cholesky solve as one fused kernel (Pallas), one GPU program a problem.

``linear_solver="fused"`` (:func:`fused_solve`, under ``vmap``). The recursion of
:func:`jaxdetumble.banded.cholesky` / :func:`~jaxdetumble.banded.cho_solve`, written with the
inverse factors ``W_k = L_k^-1``,

    S_k = D_k - M_k M_k^T,  L_k L_k^T = S_k,  M_{k+1} = O_k^T W_k^T  (M_k = L[k, k-1]),
    y_k = W_k (r_k - M_k y_{k-1}),  x_k = W_k^T (y_k - M_{k+1}^T x_{k+1}),

as one Pallas kernel in which one program (4 warps) solves one problem:

- every block is a 32 x 32 register tile (the 18 x 18 blocks padded with an identity), so the
  products ``M M^T`` and ``W O`` are matrix products (fp64 tensor-core MMA on the H100/H200);
- ``L_k`` and ``W_k`` come out of one loop of ``b`` rank-one updates: column ``j`` of the reduced
  ``S`` is column ``j`` of ``L`` over its root pivot, and ``W <- E_j^-1 W`` with
  ``E_j = I + (l_j - e_j) e_j^T`` (``L = E_0 E_1 ... E_{b-1}``), so no triangular solve is left;
- ``W_k`` and ``M_{k+1}`` are written to global memory for the backward pass and for one step
  of iterative refinement (the residual ``r - H x`` solved with the same factors), which brings
  the backward error of the inverse factors (about 50 times the scan's, 2e-14 on the solver's
  badly conditioned matrix) down to the scan's (4e-16).

A solve is then one launch that reads ``D``, ``O`` and ``r`` once, where the scan solve launches
a few library kernels for each of its ``3 n`` dependent steps (on the H100 at B = 4000 the scan
solve is 4.6 of an 8.1 us step per problem; benchmarks/RESULTS.md). The first kernel (session 9:
one GPU thread a problem, 32 problems a warp) was correct but latency-bound: 25 ms a solve, slower
than the scan at B = 1 and 4000. On an NVIDIA GPU the kernel is compiled by Triton
(``benchmarks/kernel_compile.py`` compiles it without a GPU: about 3 s, 128 registers, no
spills); elsewhere, and for blocks larger than 32, ``"fused"`` is the scan solve. Tests run the
kernel in Pallas's interpreter.

A failed factorisation (not positive definite) gives non-finite entries, as in ``banded``; they
stay in their own problem.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

TILE = 32  # the register tile of one block: blocks up to 32 x 32
NUM_WARPS = 4  # a program's warps (128 registers a thread at 4: 4 programs an H100 SM)


def _matvec(A, v, trans=False):
    """``A v`` (``A^T v``) for a narrow ``v`` (TILE, m), as a broadcast product and a sum."""
    if trans:
        return jnp.sum(A[:, :, None] * v[:, None, :], axis=0)
    return jnp.sum(A[:, :, None] * v[None, :, :], axis=1)


def _matmul(A, B):
    return jnp.dot(A, B, precision=lax.Precision.HIGHEST)


def _kernel(D_ref, O_ref, R_ref, X_ref, Y_ref, W_ref, M_ref, *, n, b, refine, barrier):
    """One problem: D, O (1, n, P, P) (``O_{n-1} = 0``), R and X (1, n, P, m), P = TILE; out
    also Y (1, n, P, m) (the forward recursion's y), W (1, n, P, P) (``W_k = L_k^-1``) and
    M (1, n + 1, P, P) (``M_k = L[k, k-1]``, ``M_0 = 0``).

    ``barrier()`` separates the passes: each reads global memory that the one before wrote,
    and a thread may read an entry another thread of the program wrote (Triton lays out a
    stored and a loaded tile differently), which the GPU makes visible only after a barrier
    (without them the H200 gave wrong solutions at 4 and 8 warps; benchmarks/RESULTS.md)."""
    P, m, dtype = D_ref.shape[-1], R_ref.shape[-1], D_ref.dtype
    i1 = lax.broadcasted_iota(jnp.int32, (P,), 0)
    rows = lax.broadcasted_iota(jnp.int32, (P, P), 0)
    cols = lax.broadcasted_iota(jnp.int32, (P, P), 1)

    def forward(k, carry):
        M, y_prev = carry
        S = D_ref[0, k] - _matmul(M, M.T)

        def column(j, c):  # L's column j from the reduced S; W <- E_j^-1 W
            S, W = c
            s = jnp.sum(jnp.where(cols == j, S, 0.0), axis=1)
            r = lax.rsqrt(jnp.sum(jnp.where(i1 == j, s, 0.0)))  # NaN if S is not positive definite
            l = jnp.where(i1 >= j, s * r, 0.0)
            w = jnp.sum(jnp.where(rows == j, W, 0.0), axis=0)  # row j of W
            u = l * r - jnp.where(i1 == j, r, 0.0)  # (l_j - e_j) / L_jj
            return S - l[:, None] * l[None, :], W - u[:, None] * w[None, :]

        _, W = lax.fori_loop(0, b, column, (S, jnp.where(rows == cols, 1.0, 0.0).astype(dtype)))
        W_ref[0, k] = W
        M_next = _matmul(W, O_ref[0, k]).T
        M_ref[0, k + 1] = M_next
        y = _matvec(W, R_ref[0, k] - _matvec(M, y_prev))
        Y_ref[0, k] = y
        return M_next, y

    M_ref[0, 0] = jnp.zeros((P, P), dtype)  # read by the refinement
    lax.fori_loop(0, n, forward, (jnp.zeros((P, P), dtype), jnp.zeros((P, m), dtype)))
    barrier()  # W, M, Y written; the backward pass reads them

    def backward(add):
        def body(kk, x_next):  # x_k = W_k^T (y_k - M_{k+1}^T x_{k+1}), into X (or added to it)
            k = n - 1 - kk
            x = _matvec(W_ref[0, k], Y_ref[0, k] - _matvec(M_ref[0, k + 1], x_next, trans=True), trans=True)
            X_ref[0, k] = X_ref[0, k] + x if add else x
            return x

        lax.fori_loop(0, n, body, jnp.zeros((P, m), dtype))

    backward(False)
    if not refine:
        return
    barrier()  # X written; the refinement reads its neighbours

    # One step of iterative refinement, with the factors in hand: the inverse factors cost
    # about 50 times the scan's backward error; the residual's solve removes it.
    def refine(k, y_prev):  # y_k of the residual r_k - (H x)_k
        x_at = lambda i: jnp.where((i >= 0) & (i < n), X_ref[0, jnp.clip(i, 0, n - 1)], 0.0)
        Hx = (_matvec(D_ref[0, k], x_at(k)) + _matvec(O_ref[0, k], x_at(k + 1))
              + _matvec(O_ref[0, jnp.maximum(k - 1, 0)], x_at(k - 1), trans=True))
        y = _matvec(W_ref[0, k], R_ref[0, k] - Hx - _matvec(M_ref[0, k], y_prev))
        Y_ref[0, k] = y
        return y

    lax.fori_loop(0, n, refine, jnp.zeros((P, m), dtype))
    barrier()  # the residual's Y written; the second backward pass reads it
    backward(True)


def kernel_solve(D, O, R, interpret=None, *, num_warps=NUM_WARPS, refine=True):
    """Solve H X = R for a batch: D (B, n, b, b), O (B, n - 1, b, b), R (B, n, b, m) -> X.

    ``interpret=None`` (the default): the Triton kernel where the computation runs on an NVIDIA
    GPU, the scan solve of :mod:`jaxdetumble.banded` elsewhere (chosen when lowering, by
    ``lax.platform_dependent``) and for blocks larger than ``TILE``; ``True``: the kernel in
    Pallas's interpreter (tests); ``False``: the Triton kernel. ``num_warps`` (a program's warps)
    and ``refine`` (the step of iterative refinement) are for benchmarks/step_profile.py."""
    if D.shape[-1] > TILE:
        return _scan_solve(D, O, R)
    if interpret is None:
        if jax.default_backend() != "gpu":  # no GPU here: do not even trace the kernel
            return _scan_solve(D, O, R)
        kernel = functools.partial(_pallas_solve, interpret=False, num_warps=num_warps, refine=refine)
        return lax.platform_dependent(D, O, R, cuda=kernel, default=_scan_solve)
    return _pallas_solve(D, O, R, interpret, num_warps=num_warps, refine=refine)


def _scan_solve(D, O, R):
    from jaxdetumble.banded import solve_many

    return jax.vmap(solve_many)(D, O, R)


def _pallas_solve(D, O, R, interpret, num_warps=NUM_WARPS, refine=True):
    """The kernel over the batch, one program a problem, blocks padded to TILE x TILE (an
    identity in the padding of D), right sides to a power of two of at least 2 columns."""
    from jax.experimental import pallas as pl

    B, n, b, _ = D.shape
    m = R.shape[-1]
    mp = max(2, 1 << (m - 1).bit_length())
    pad = lambda a, *shape: jnp.pad(a, [(0, s - d) for d, s in zip(a.shape, a.shape[:1] + shape)])
    D = pad(D, n, TILE, TILE) + jnp.diag((jnp.arange(TILE) >= b).astype(D.dtype))[None, None]
    O = pad(O, n, TILE, TILE)  # O_{n-1} = 0
    R = pad(R, n, TILE, mp)
    spec = lambda *shape: pl.BlockSpec((1,) + shape, lambda g: (g,) + (0,) * len(shape))
    out = lambda *shape: jax.ShapeDtypeStruct((B,) + shape, D.dtype)
    kwargs, barrier = {}, lambda: None  # the interpreter runs a program sequentially
    if not interpret:
        from jax.experimental.pallas import triton as plt

        kwargs["compiler_params"] = plt.CompilerParams(num_warps=num_warps, num_stages=1)
        barrier = plt.debug_barrier  # __syncthreads: the program's threads see each other's stores
    X, _, _, _ = pl.pallas_call(
        functools.partial(_kernel, n=n, b=b, refine=refine, barrier=barrier),
        out_shape=(out(n, TILE, mp), out(n, TILE, mp), out(n, TILE, TILE), out(n + 1, TILE, TILE)),
        grid=(B,),
        in_specs=[spec(n, TILE, TILE), spec(n, TILE, TILE), spec(n, TILE, mp)],
        out_specs=(spec(n, TILE, mp), spec(n, TILE, mp), spec(n, TILE, TILE), spec(n + 1, TILE, TILE)),
        interpret=interpret, name="block_tridiagonal_cholesky_solve", **kwargs,
    )(D, O, R)
    return X[:, :, :b, :m]


WARPS = (1, 2, 4, 8)


def fused_solver(num_warps=None, refine=True):
    """``"fused"``: ``solve(D, O, R)``, H X = R (D (n, b, b), O (n - 1, b, b), R (n, b, m)) by
    the fused kernel with ``num_warps`` warps a program (None: :data:`NUM_WARPS`) and, with
    ``refine``, its step of iterative refinement; under
    ``vmap`` one program a problem (one problem alone is a batch of one). (H200, B = 4000: the
    solve 4.54 us a problem with 2 warps against 5.42 with 4; B = 1: 1.13 against 1.08 ms.)"""
    warps = NUM_WARPS if num_warps is None else num_warps
    if warps not in WARPS:
        raise ValueError(f"num_warps={num_warps!r} must be one of {WARPS}")
    return _fused_solver(warps, bool(refine))


@functools.cache
def _fused_solver(warps, refine):
    """One solve function per variant (so that jit caches see the same function)."""
    kw = dict(num_warps=warps, refine=refine)

    @jax.custom_batching.custom_vmap
    def solve(D, O, R):
        return kernel_solve(D[None], O[None], R[None], **kw)[0]

    @solve.def_vmap
    def _vmap(axis_size, in_batched, D, O, R):
        full = lambda a, batched: a if batched else jnp.broadcast_to(a, (axis_size,) + a.shape)
        return kernel_solve(*(full(a, bt) for a, bt in zip((D, O, R), in_batched)), **kw), True

    return solve


fused_solve = fused_solver()
