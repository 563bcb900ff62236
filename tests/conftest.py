"""Strict JAX configuration for the whole suite: float64 and no implicit rank promotion.

Compiled programs are shared through a persistent compilation cache private to the session (a
fresh temporary directory, removed at the end, unless ``JAX_COMPILATION_CACHE_DIR`` is set): the
notebooks' fresh kernels and the command-line subprocesses then reuse what the suite, or an
earlier notebook, already compiled, instead of compiling the same solver again.
"""

import os
import shutil
import tempfile

import jax

_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxdetumble-jit-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


def pytest_unconfigure(config):
    if _OWN_CACHE:
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
