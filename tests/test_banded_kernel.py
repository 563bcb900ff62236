"""The fused block-tridiagonal Cholesky kernel (linear_solver="fused") without a GPU: its
arithmetic on numpy, the Pallas kernel itself in the interpreter, and its lowering to one
Triton kernel for CUDA."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdetumble import banded, banded_kernel
from tests.test_banded import _random_banded


def _lanes_batch(n, b, W, m, seed):
    """W random SPD block-tridiagonal systems, lanes last, and their dense solutions."""
    cases = [_random_banded(n, b, seed + i) for i in range(W)]
    rng = np.random.default_rng(seed)
    R = rng.normal(size=(n, b, m, W))
    D = np.stack([np.asarray(c[1]) for c in cases], axis=-1)
    O = np.stack([np.asarray(c[2]) for c in cases], axis=-1).reshape(n - 1, b, b, W)
    X = np.stack([np.linalg.solve(c[0], R[..., w].reshape(n * b, m)).reshape(n, b, m)
                  for w, c in enumerate(cases)], axis=-1)
    return D, O, R, X


def test_kernel_arithmetic_at_full_block_size():
    """The kernel's 18 x 18 arithmetic (run on numpy arrays) against dense solves, two
    right-hand sides; an indefinite block in one lane makes that lane, and only it, non-finite."""
    D, O, R, X = _lanes_batch(5, 18, 6, 2, 0)
    np.testing.assert_allclose(banded_kernel.reference_solve(D, O, R), X, rtol=1e-11, atol=1e-12)
    D[2, :, :, 3] = -np.eye(18)
    x = banded_kernel.reference_solve(D, O, R)
    assert not np.isfinite(x[..., 3]).all()
    np.testing.assert_allclose(np.delete(x, 3, axis=-1), np.delete(X, 3, axis=-1), rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("n, b, W, m", [(1, 3, 37, 1), (2, 3, 37, 1), (5, 3, 37, 1), (3, 18, 5, 2)])
def test_pallas_kernel_in_the_interpreter(n, b, W, m):
    """The Pallas kernel itself (interpreter): 3 x 3 blocks on 37 lanes (the last tile padded),
    and the full 18 x 18 blocks with two right-hand sides (the free-T solve); every lane against
    its dense solve."""
    D, O, R, X = _lanes_batch(n, b, W, m, 20 + n)
    x = banded_kernel.lane_kernel_solve(jnp.asarray(D), jnp.asarray(O), jnp.asarray(R), interpret=True)
    assert x.shape == X.shape
    np.testing.assert_allclose(np.asarray(x), X, rtol=1e-11, atol=1e-12)


def test_lowers_to_one_triton_kernel_for_cuda():
    """For an NVIDIA GPU the whole solve of N = 50 blocks of 18 x 18 is one Triton kernel
    launch (lowered here without a GPU)."""
    n, b, W = 51, 18, 40
    args = (jnp.ones((n, b, b, W)), jnp.zeros((n - 1, b, b, W)), jnp.ones((n, b, 1, W)))
    target = "__gpu$xla.gpu.triton"
    exported = jax.export.export(
        jax.jit(lambda D, O, R: banded_kernel.lane_kernel_solve(D, O, R, interpret=False)),
        platforms=["cuda"], disabled_checks=[jax.export.DisabledSafetyCheck.custom_call(target)],
    )(*args)
    text = exported.mlir_module()
    assert text.count(f"@{target}") == 1
    assert "tensor<2x51x18x18x32xf64>" in text  # lanes padded to whole tiles of 32
    assert exported.out_avals[0].shape == (n, b, 1, W)


def test_fused_under_vmap_without_a_gpu_is_the_scan():
    """Without a GPU, "fused" is the scan solve (same numbers under vmap, one lane alone too)."""
    cases = [_random_banded(6, 4, 30 + i) for i in range(3)]
    D = jnp.stack([c[1] for c in cases])
    O = jnp.stack([c[2] for c in cases])
    r = jnp.asarray(np.random.default_rng(3).normal(size=(3, 6, 4, 2)))
    fused = jax.jit(jax.vmap(lambda D, O, r: banded.solve_many(D, O, r, "fused")))(D, O, r)
    scan = jax.jit(jax.vmap(lambda D, O, r: banded.solve_many(D, O, r, "scan")))(D, O, r)
    np.testing.assert_array_equal(np.asarray(fused), np.asarray(scan))
    one = banded.solve_many(D[1], O[1], r[1], "fused")
    np.testing.assert_allclose(np.asarray(one), np.asarray(scan[1]), rtol=1e-13, atol=1e-14)
    # the kernel's vmap rule (lanes last, unbatched operands broadcast), here with the scan
    # behind it: the matrix of problem 0 shared by three right-hand sides
    shared = jax.vmap(banded_kernel.fused_solve, in_axes=(None, None, 0))(D[0], O[0], r)
    for i in range(3):
        np.testing.assert_allclose(np.asarray(shared[i]), np.asarray(banded.solve_many(D[0], O[0], r[i])),
                                   rtol=1e-13, atol=1e-14)
