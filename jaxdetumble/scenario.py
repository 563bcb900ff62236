"""The detumbling problem's data: target, initial motion, horizon, weights and bounds.

Conventions (SI units throughout; the inertial frame is the base frame at t0, see
:mod:`jaxdetumble.dynamics` and :mod:`jaxdetumble.rotations`):

- state ``x = [p(3), psi(3), v(3), psidot(3)]`` (paper eq. 7): CoM position (m), z-y-x Euler
  angles (rad), CoM velocity (m/s), Euler-angle rates (rad/s);
- control ``u = F_t = [f(3), tau(3)]``: total force (N) and torque about the CoM (N m) on the
  target, inertial frame;
- objective ``Gamma = w1 T + w2 int_0^T F_dis^T F_dis dt`` (paper eq. 13); ``T = None`` means the
  detumbling time is a decision variable in ``T_bounds``; with a fixed T, ``w1 T`` is a constant.

Fields of :class:`Scenario` (float64 arrays, shapes as listed; ``name`` is static):

==================  =======  ========================================================================
field               shape    meaning
==================  =======  ========================================================================
mass                ()       target mass (kg)
inertia             (3, 3)   body inertia about the CoM, body axes (kg m^2), symmetric positive definite
p0                  (3,)     initial CoM position (m)
psi0                (3,)     initial z-y-x Euler angles (rad)
v0                  (3,)     initial CoM velocity (m/s)
omega0              (3,)     initial angular velocity, inertial frame (rad/s)
T                   () / -   fixed detumbling time (s), or None when the time is free
T_bounds            (2,)     [lo, hi] range of a free T (s)
w1, w2              ()       objective weights (paper eq. 13)
x_lower             (12,)    absolute lower state bounds, state order above
x_upper             (12,)    absolute upper state bounds
u_lower             (6,)     lower wrench bounds [f, tau]
u_upper             (6,)     upper wrench bounds
max_rotation_angle  () / -   optional: bound (rad, in (0, pi)) on the angle of the rotation from
                             the initial attitude (attitude="quaternion"); None (default): no bound
==================  =======  ========================================================================

Attitude forms (``solve(..., attitude=...)``, :mod:`jaxdetumble.attitude`): with ``"euler"`` (the
default, the paper's) the bounds are exactly as listed and ``max_rotation_angle`` must be None (a
rotation-angle bound is not a box on Euler angles, so it is refused). With ``"quaternion"`` the
Euler-angle box ``x_lower[3:6]``, ``x_upper[3:6]`` is ignored (it is still validated here) and
``max_rotation_angle`` bounds the attitude; ``x_lower[9:12]``, ``x_upper[9:12]`` bound the
components of the inertial angular velocity omega instead of psidot (so ``solve`` checks that
``omega0`` lies in them; the checks here still validate ``psidot0`` and ``psi0``, whatever the form).

Pytree: every numeric field is a leaf, ``name`` is static; ``T = None`` and
``max_rotation_angle = None`` have no leaf, so fixed and free time (and a scenario with or
without a rotation-angle bound) are different tree structures. Values are checked when a scenario is built
(``Scenario(...)``, :meth:`Scenario.replace`, :func:`load_scenario`); a check is skipped for any
traced value. Flattening/unflattening (jit, vmap, grad, tree.map) never converts or checks, so
batches with a leading axis (``jax.tree.map(lambda *a: jnp.stack(a), s1, s2)``) and cotangent
scenarios are fine.

TOML files: flat keys named as the fields (``inertia`` a nested 3x3 list, ``T`` a number or
``"free"``), optional ``name`` and ``description``, and optional ``base = "paper"`` (a packaged
name, or a path relative to the file) whose values the file's keys override.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import os
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxdetumble.rotations import rate_matrix_inv

_SHAPES = {
    "mass": (),
    "inertia": (3, 3),
    "p0": (3,),
    "psi0": (3,),
    "v0": (3,),
    "omega0": (3,),
    "T": (),
    "T_bounds": (2,),
    "w1": (),
    "w2": (),
    "x_lower": (12,),
    "x_upper": (12,),
    "u_lower": (6,),
    "u_upper": (6,),
    "max_rotation_angle": (),
}
OPTIONAL_FIELDS = ("max_rotation_angle",)  # array fields that may be left out (None)
SCENARIO_FIELDS = tuple(f for f in _SHAPES if f not in OPTIONAL_FIELDS)  # the required array fields
SCENARIO_NAMES = ("paper", "time-weighted")  # the packaged scenarios
_ARRAY_FIELDS = SCENARIO_FIELDS + OPTIONAL_FIELDS
_ALL_FIELDS = _ARRAY_FIELDS + ("name",)
_TOML_KEYS = _ALL_FIELDS + ("base", "description")
_BETA = 4  # index of beta (the Euler singularity's angle) in the state
_REL_TOL = 1e-9  # inertia symmetry and triangle-inequality tolerance


@dataclasses.dataclass(frozen=True, eq=False)
class Scenario:
    """One detumbling problem; see the module docstring for fields, units and frames."""

    mass: jax.Array
    inertia: jax.Array
    p0: jax.Array
    psi0: jax.Array
    v0: jax.Array
    omega0: jax.Array
    T: jax.Array | None
    T_bounds: jax.Array
    w1: jax.Array
    w2: jax.Array
    x_lower: jax.Array
    x_upper: jax.Array
    u_lower: jax.Array
    u_upper: jax.Array
    max_rotation_angle: jax.Array | None = None
    name: str = "custom"

    def __post_init__(self):
        for field in _ARRAY_FIELDS:
            value = getattr(self, field)
            if not (field in ("T",) + OPTIONAL_FIELDS and value is None):
                object.__setattr__(self, field, _as_float64(field, value))
        if not isinstance(self.name, str):
            raise ValueError(f"name must be a str, got name={self.name!r}")
        _validate(self)

    @property
    def free_time(self) -> bool:
        """True when T is a decision variable in T_bounds (T is None)."""
        return self.T is None

    @property
    def x0(self) -> jax.Array:
        """Initial state (12,) ``[p0, psi0, v0, psidot0]``, ``psidot0 = N(psi0)^-1 omega0``."""
        psidot0 = rate_matrix_inv(self.psi0) @ self.omega0
        return jnp.concatenate([self.p0, self.psi0, self.v0, psidot0])

    def replace(self, **fields) -> Scenario:
        """A validated copy with ``fields`` replaced."""
        unknown = sorted(set(fields) - set(_ALL_FIELDS))
        if unknown:
            raise ValueError(f"unknown Scenario field(s) {unknown}; fields are {list(_ALL_FIELDS)}")
        return dataclasses.replace(self, **fields)


# Custom (un)flatten: rebuilding from leaves must not convert or validate (tracers, batches,
# cotangents, jax's placeholder objects), so it bypasses __init__.
def _flatten_with_keys(s):
    children = tuple((jax.tree_util.GetAttrKey(f), getattr(s, f)) for f in _ARRAY_FIELDS)
    return children, s.name


def _flatten(s):
    return tuple(getattr(s, f) for f in _ARRAY_FIELDS), s.name


def _unflatten(name, children):
    s = object.__new__(Scenario)
    for field, value in zip(_ARRAY_FIELDS, children, strict=True):
        object.__setattr__(s, field, value)
    object.__setattr__(s, "name", name)
    return s


jax.tree_util.register_pytree_with_keys(Scenario, _flatten_with_keys, _unflatten, _flatten)


def make_scenario(**fields) -> Scenario:
    """``Scenario(**fields)``, but unknown or missing fields raise ``ValueError``."""
    unknown = sorted(set(fields) - set(_ALL_FIELDS))
    missing = [f for f in SCENARIO_FIELDS if f not in fields]
    if unknown or missing:
        raise ValueError(f"make_scenario: unknown field(s) {unknown}, missing field(s) {missing}")
    return Scenario(**fields)


def load_scenario(name_or_path: str | os.PathLike) -> Scenario:
    """Load a packaged scenario (``"paper"``, ``"time-weighted"``) or a TOML file."""
    fields, label = _read_fields(name_or_path, None, ())
    try:
        return Scenario(**fields)
    except ValueError as e:
        raise ValueError(f"{label}: {e}") from None


# ---------------------------------------------------------------------------------------------
# Conversion and validation.


def traced(*trees) -> bool:
    """Whether any leaf of ``trees`` is a JAX tracer (inside ``jit``, ``vmap`` or a derivative):
    the checks of concrete values skip those."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(trees))


def _as_float64(field, value):
    if traced(value):  # a traced conversion (e.g. a weakly typed tracer under grad)
        return value if value.dtype == jnp.float64 and not value.weak_type else value.astype(jnp.float64)
    try:
        with jax.ensure_compile_time_eval():  # a concrete value stays concrete under jit
            return jnp.asarray(value, dtype=jnp.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{field}: cannot convert {value!r} to a float64 array ({e})") from None


def _fmt(a) -> str:
    return repr(np.asarray(a).tolist())


def _concrete(s, *fields):
    """The fields as numpy arrays, or None if any of them is traced."""
    values = [getattr(s, f) for f in fields]
    if traced(*values):
        return None
    return [np.asarray(v) for v in values]


def _validate(s: Scenario) -> None:
    # Concrete values are checked even while a jit traces (grad or jit of a replace).
    with jax.ensure_compile_time_eval():
        _validate_concrete(s)


def _validate_concrete(s: Scenario) -> None:
    for field, shape in _SHAPES.items():
        value = getattr(s, field)
        if value is None or traced(value):
            continue
        a = np.asarray(value)
        if a.shape != shape:
            raise ValueError(f"{field} must have shape {shape}, got shape {a.shape}: {field}={_fmt(a)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{field} must be finite, got {field}={_fmt(a)}")

    if (c := _concrete(s, "mass")) and not c[0] > 0:
        raise ValueError(f"mass must be > 0, got mass={_fmt(c[0])}")
    if c := _concrete(s, "inertia"):
        _check_inertia(c[0])
    if s.T is not None and (c := _concrete(s, "T")) and not c[0] > 0:
        raise ValueError(f"T must be > 0 (or None for a free time), got T={_fmt(c[0])}")
    if (c := _concrete(s, "T_bounds")) and not 0 < c[0][0] < c[0][1]:
        raise ValueError(f"T_bounds must satisfy 0 < T_bounds[0] < T_bounds[1], got T_bounds={_fmt(c[0])}")
    for field in ("w1", "w2"):
        if (c := _concrete(s, field)) and not c[0] >= 0:
            raise ValueError(f"{field} must be >= 0, got {field}={_fmt(c[0])}")
    if (c := _concrete(s, "w1", "w2")) and c[0] == 0 and c[1] == 0:
        raise ValueError("w1 and w2 are both zero: the objective would be identically zero")

    for lo_name, hi_name in (("x_lower", "x_upper"), ("u_lower", "u_upper")):
        if c := _concrete(s, lo_name, hi_name):
            lo, hi = c
            if (bad := np.flatnonzero(lo > hi)).size:
                i = bad[0]
                raise ValueError(f"{lo_name}[{i}]={float(lo[i])!r} > {hi_name}[{i}]={float(hi[i])!r}")
    half_pi = 0.5 * math.pi
    for field in ("x_lower", "x_upper"):
        if (c := _concrete(s, field)) and not abs(c[0][_BETA]) < half_pi:
            raise ValueError(
                f"{field}[{_BETA}]={float(c[0][_BETA])!r} reaches the Euler singularity: the beta bounds "
                "must lie inside (-pi/2, pi/2)"
            )
    if (c := _concrete(s, "psi0")) and not abs(c[0][1]) < half_pi:
        raise ValueError(f"psi0[1]={float(c[0][1])!r} is at or beyond the Euler singularity |beta| = pi/2")
    if s.max_rotation_angle is not None and (c := _concrete(s, "max_rotation_angle")) \
            and not 0 < c[0] < math.pi:
        raise ValueError(
            f"max_rotation_angle must lie in (0, pi) rad (or be None for no bound), got "
            f"max_rotation_angle={_fmt(c[0])}")

    if c := _concrete(s, "p0", "psi0", "v0", "x_lower", "x_upper"):
        p0, psi0, v0, lo, hi = c
        _check_in_bounds(np.concatenate([p0, psi0, v0]), ("p0", "psi0", "v0"), lo[:9], hi[:9], 0, "")
        if (c := _concrete(s, "omega0")) is not None:
            psidot0 = np.asarray(rate_matrix_inv(jnp.asarray(psi0)) @ jnp.asarray(c[0]))
            note = f" (N(psi0)^-1 omega0, omega0={_fmt(c[0])})"
            _check_in_bounds(psidot0, ("psidot0",), lo[9:], hi[9:], 9, note)


def _check_inertia(inertia):
    scale = np.max(np.abs(inertia))
    if np.max(np.abs(inertia - inertia.T)) > _REL_TOL * scale:
        raise ValueError(f"inertia must be symmetric (rel. tol {_REL_TOL}), got inertia={_fmt(inertia)}")
    moments = np.linalg.eigvalsh(0.5 * (inertia + inertia.T))  # ascending
    if not moments[0] > 0:
        raise ValueError(
            f"inertia must be positive definite, got principal moments {_fmt(moments)}: "
            f"inertia={_fmt(inertia)}"
        )
    if moments[0] + moments[1] < moments[2] * (1.0 - _REL_TOL):
        raise ValueError(
            f"inertia principal moments {_fmt(moments)} violate the triangle inequality I1 + I2 >= I3 "
            f"(no rigid body has them): inertia={_fmt(inertia)}"
        )


def _check_in_bounds(values, names, lo, hi, offset, note):
    for j in np.flatnonzero((values < lo) | (values > hi)):
        name = names[j // 3]
        k = offset + j
        raise ValueError(
            f"{name}[{j % 3}]={float(values[j])!r}{note} outside bounds [x_lower[{k}], x_upper[{k}]] = "
            f"[{float(lo[j])!r}, {float(hi[j])!r}]"
        )


# ---------------------------------------------------------------------------------------------
# TOML files.


def _read_fields(ref, origin: Path | None, chain: tuple[str, ...]):
    """Field values of a scenario reference (packaged name or path), ``base`` resolved."""
    if isinstance(ref, str) and ref in SCENARIO_NAMES:
        resource = importlib.resources.files("jaxdetumble") / "scenarios" / f"{ref}.toml"
        label, stem, directory = f"packaged scenario {ref!r} ({resource})", ref, None
        text = resource.read_text(encoding="utf-8")
    else:
        path = Path(ref)
        if origin is not None and not path.is_absolute():
            path = origin / path
        label, stem, directory = str(path), path.stem, path.parent
        if not path.is_file():
            raise ValueError(f"scenario file not found: {path} (packaged scenarios: {list(SCENARIO_NAMES)})")
        text = path.read_text(encoding="utf-8")
    if label in chain:
        raise ValueError(f"{label}: circular base chain {list(chain) + [label]}")

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{label}: invalid TOML: {e}") from None
    unknown = sorted(set(data) - set(_TOML_KEYS))
    if unknown:
        raise ValueError(f"{label}: unknown key(s) {unknown}; allowed keys are {list(_TOML_KEYS)}")

    fields = {}
    if "base" in data:
        base = data["base"]
        if not isinstance(base, str):
            raise ValueError(f"{label}: base must be a scenario name or path, got base={base!r}")
        fields, _ = _read_fields(base, directory, chain + (label,))
    fields.update({k: v for k, v in data.items() if k in _ALL_FIELDS})
    if "name" not in data:
        fields["name"] = stem
    if isinstance(fields.get("T"), str):
        if fields["T"] != "free":
            raise ValueError(f'{label}: T must be a number or "free", got T={fields["T"]!r}')
        fields["T"] = None
    missing = [f for f in SCENARIO_FIELDS if f not in fields]
    if missing:
        raise ValueError(f'{label}: missing key(s) {missing} (give them, or start from base = "paper")')
    return fields, label
