"""The JAX setup the profiling scripts start with: float64 on, and the platform pinned to the CPU
for ``--device cpu`` (before anything touches a backend)."""


def start_jax(device: str | None):
    import jax

    jax.config.update("jax_enable_x64", True)
    if device == "cpu":
        jax.config.update("jax_platforms", "cpu")
    return jax
