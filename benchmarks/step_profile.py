"""Where one Gauss-Newton step's time goes, per problem, for a vmapped batch of identical problems.

    python -m benchmarks.step_profile --batch-sizes 1 64 [--device cpu|gpu]

Times (warm, compile excluded) the whole solver step and its parts on the paper scenario
(trapezoidal, N = 50): the Gauss-Newton model (residuals and Jacobians), the normal matrix, the
block-tridiagonal solves of :mod:`jaxdetumble.banded` (the sequential block Cholesky by
``lax.scan``, the solver's default, and block cyclic reduction, its ``linear_solver="cyclic"``),
and, for
comparison, the same factorisation and solve written as elementwise operations with the batch as
the innermost (vector-lane) axis (the "small factorisations unrolled over vector lanes" of
issue 5: :func:`lane_solve`) and, on the CPU, LAPACK's banded Cholesky (``dpbtrf`` and
``dpbtrs`` from scipy, which jax depends on) through ``jax.pure_callback``: :func:`lapack_solve`.
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy.linalg import lapack


def _chol(A):
    """Cholesky of (b, b, B) matrices, column by column (left-looking), lanes last."""
    b = A.shape[0]
    cols = []
    for j in range(b):
        if j:
            C = jnp.stack(cols, axis=1)  # (b, j, B): the columns so far
            v = A[:, j] - jnp.sum(C * C[j][None], axis=1)
        else:
            v = A[:, j]
        cols.append(jnp.where((jnp.arange(b) >= j)[:, None], v / jnp.sqrt(v[j]), 0.0))
    return jnp.stack(cols, axis=1)


def _trsm(L, R, trans=False):
    """Solve L X = R (or L^T X = R) for (b, b, B) L and (b, m, B) R, row by row."""
    b = L.shape[0]
    rows = [None] * b
    for i in (reversed(range(b)) if trans else range(b)):
        done = range(i + 1, b) if trans else range(i)
        if done:
            Li = L[i + 1:, i] if trans else L[i, :i]
            rows[i] = (R[i] - jnp.sum(Li[:, None] * jnp.stack([rows[k] for k in done]), axis=0)) / L[i, i]
        else:
            rows[i] = R[i] / L[i, i]
    return jnp.stack(rows)


def lane_solve(D, O, r):
    """The block-tridiagonal solve of :func:`jaxdetumble.banded.solve`, lanes last:
    D (n, b, b, B), O (n - 1, b, b, B), r (n, b, B)."""
    L0 = _chol(D[0])

    def factor(Lp, DO):
        Dk, Ok = DO
        M = jnp.swapaxes(_trsm(Lp, Ok), 0, 1)
        Lk = _chol(Dk - jnp.sum(M[:, None] * M[None], axis=2))
        return Lk, (Lk, M)

    _, (Ld, Ls) = lax.scan(factor, L0, (D[1:], O))
    Ld = jnp.concatenate([L0[None], Ld])
    r = r[:, :, None]
    y0 = _trsm(Ld[0], r[0])

    def fwd(yp, inp):
        Lk, Mk, rk = inp
        yk = _trsm(Lk, rk - jnp.sum(Mk[:, :, None] * yp[None], axis=1))
        return yk, yk

    _, ys = lax.scan(fwd, y0, (Ld[1:], Ls, r[1:]))
    y = jnp.concatenate([y0[None], ys])
    xn = _trsm(Ld[-1], y[-1], trans=True)

    def bwd(xk1, inp):
        Lk, Mk, yk = inp
        xk = _trsm(Lk, yk - jnp.sum(jnp.swapaxes(Mk, 0, 1)[:, :, None] * xk1[None], axis=1), trans=True)
        return xk, xk

    _, xs = lax.scan(bwd, xn, (Ld[:-1], Ls, y[:-1]), reverse=True)
    return jnp.concatenate([xs, xn[None]])[:, :, 0]


@functools.lru_cache
def _band_index(n, b):
    """Where each entry of LAPACK's lower band storage comes from in ``[D.ravel(), O.ravel()]``
    (index ``-1``: outside the matrix, stored as 0)."""
    kd = 2 * b - 1
    idx = np.full((kd + 1, n * b), -1)
    for k in range(n):
        for j in range(b):  # column j of block column k holds H[k b + j + d, k b + j]
            col = k * b + j
            idx[: b - j, col] = k * b * b + np.arange(j, b) * b + j  # D[k][j:, j]
            if k < n - 1:  # H[k+1, k] = O[k]^T: rows of O[k]
                idx[b - j: 2 * b - j, col] = n * b * b + k * b * b + j * b + np.arange(b)
    return idx


def _lapack_one(D, O, r):
    """dpbtrf + dpbtrs of one block-tridiagonal system (numpy, lower band storage)."""
    n, b, _ = D.shape
    idx = _band_index(n, b)
    src = np.concatenate([D.ravel(), O.ravel(), [0.0]])
    c, info = lapack.dpbtrf(src[idx], lower=1)
    x, _ = lapack.dpbtrs(c, r.reshape(-1), lower=1)
    return x.reshape(n, b) if info == 0 else np.full((n, b), np.nan)


def lapack_solve(D, O, r):
    """The solve of :func:`jaxdetumble.banded.solve` by LAPACK, batched: one callback per batch."""

    def host(D, O, r):
        D, O, r = (np.asarray(a) for a in (D, O, r))
        return np.stack([_lapack_one(*a) for a in zip(D, O, r)]).astype(r.dtype)

    return jax.pure_callback(host, jax.ShapeDtypeStruct(r.shape, r.dtype), D, O, r)


def _time(f, args, repeats):
    f = jax.jit(f)
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = f(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / repeats, compile_s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64])
    ap.add_argument("--device", choices=["cpu", "gpu"], default="cpu")
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args(argv)
    if args.device == "cpu":
        jax.config.update("jax_platforms", "cpu")

    import jaxdetumble as jd
    from jaxdetumble import banded, solver
    from jaxdetumble import nlp as _nlp

    sc = jd.load_scenario("paper")
    p = _nlp.build_nlp(sc, "trapezoidal", 50)
    opts = solver.SolverOptions()
    cyclic = solver.SolverOptions(linear_solver="cyclic")
    s = solver.init(p, *_nlp.initial_guess(p, sc), opts)
    D, O, _, _ = _nlp.local_model(p, s.Z.z, s.T.z).normal(s.rho)
    D = D + 1e-3 * jnp.eye(D.shape[-1])  # a damping that makes it positive definite
    r = jnp.asarray(np.random.default_rng(0).normal(size=D.shape[:2]))
    lanes = lambda D, O, r: jnp.moveaxis(lane_solve(*(jnp.moveaxis(a, 0, -1) for a in (D, O, r))), -1, 0)
    parts = {
        "solver step": (lambda s: solver.step(p, opts, s), (s,)),
        "solver step, linear_solver=\"cyclic\"": (lambda s: solver.step(p, cyclic, s), (s,)),
        "Gauss-Newton model": (lambda z, t: _nlp.local_model(p, z, t), (s.Z.z, s.T.z)),
        "model + normal matrix": (lambda z, t: _nlp.local_model(p, z, t).normal(1e4), (s.Z.z, s.T.z)),
        "block Cholesky (scan)": (jax.vmap(banded.cholesky), None),
        "block Cholesky + solve (scan)": (jax.vmap(lambda D, O, r: banded.solve(D, O, r)[0]), None),
        "cyclic reduction solve": (jax.vmap(lambda D, O, r: banded.solve(D, O, r, "cyclic")[0]), None),
        "lanes-last Cholesky + solve": (lanes, None),
    }
    if args.device == "cpu":
        parts["LAPACK banded Cholesky + solve (callback)"] = (lapack_solve, None)
    print(f"device {jax.devices()[0]}; paper scenario, trapezoidal, N = 50 (blocks {D.shape})")
    print("| part | B | ms per problem | compile s |\n| --- | --- | --- | --- |")
    for B in args.batch_sizes:
        bat = lambda *a: jax.tree.map(lambda x: jnp.broadcast_to(x, (B,) + jnp.shape(x)), a)
        for name, (f, a) in parts.items():
            if a is None:  # linear algebra: takes batched arrays itself
                a = bat(D, O) if name == "block Cholesky (scan)" else bat(D, O, r)
            else:
                f, a = jax.vmap(f), bat(*a)
            dt, c = _time(f, a, args.repeats)
            print(f"| {name} | {B} | {dt / B * 1e3:.3f} | {c:.1f} |")
    ref = parts["block Cholesky + solve (scan)"][0](*bat(D, O, r))
    err = jnp.max(jnp.abs(lanes(*bat(D, O, r)) - ref)) / jnp.max(jnp.abs(ref))
    print(f"lanes-last against banded.solve: max |dx| / max |x| = {float(err):.1e}")
    cyc = parts["cyclic reduction solve"][0](*bat(D, O, r))
    err = jnp.max(jnp.abs(cyc - ref)) / jnp.max(jnp.abs(ref))
    print(f"cyclic reduction against banded.solve: max |dx| / max |x| = {float(err):.1e}")
    if args.device == "cpu":
        err = jnp.max(jnp.abs(lapack_solve(*bat(D, O, r)) - ref)) / jnp.max(jnp.abs(ref))
        print(f"LAPACK banded against banded.solve: max |dx| / max |x| = {float(err):.1e}")


if __name__ == "__main__":
    main()
