"""Writing solutions: the full arrays as ``.npz``, a summary as ``.json``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from jaxdetumble.scenario import OPTIONAL_FIELDS, SCENARIO_FIELDS


def summary(solution) -> dict:
    """Scalars a user reads first (SI units)."""
    st = solution.stats
    return {
        "scenario": getattr(solution.scenario, "name", "custom"),
        "method": solution.method,
        "attitude": solution.attitude,
        "nodes": int(np.asarray(solution.t).shape[0] - 1),
        "status": solution.status_enum.name.lower(),
        "message": solution.message,
        "converged": bool(solution.converged),
        "cost": float(solution.cost),
        "T": float(solution.T),
        "peak_base_force_N": float(solution.peak_force),
        "peak_base_torque_Nm": float(solution.peak_torque),
        "gn_iterations": int(st.gn_iterations),
        "outer_iterations": int(st.outer_iterations),
        "max_defect": float(st.max_defect),
        "max_bound_violation": float(st.max_bound_violation),
        "stationarity": float(st.stationarity),
        "fallback": bool(st.fallback),
        # nodes with some component of each group on a bound (Solution.active_bound_counts)
        "active_bound_nodes": {k: int(v) for k, v in solution.active_bound_counts().items()},
    }


def save_solution(solution, directory, extra_arrays: dict | None = None, stem="solution"):
    """Write ``stem.npz`` (trajectory, scenario, stats, extra arrays) and ``stem.json``."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(getattr(solution, k)) for k in
              ("t", "T", "states", "controls", "disturbance", "cost", "status", "multipliers",
               "bound_multipliers", "active_bounds", "quaternions", "angular_velocity")}
    for k in SCENARIO_FIELDS + OPTIONAL_FIELDS:
        v = getattr(solution.scenario, k)
        if v is not None:
            arrays[f"scenario_{k}"] = np.asarray(v)
    for k, v in vars(solution.stats).items():
        arrays[f"stats_{k}"] = np.asarray(v)
    arrays.update(extra_arrays or {})
    np.savez(out / f"{stem}.npz", **arrays)
    (out / f"{stem}.json").write_text(json.dumps(summary(solution), indent=2) + "\n")
    return out / f"{stem}.npz", out / f"{stem}.json"
