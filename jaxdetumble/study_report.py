"""The report of a Monte-Carlo study: ``report.md`` and its plots, from the per-sample table.

``write_report(result)`` writes ``report.md`` (success rate, status counts, every non-converged
sample with its status message, the verification summary, percentiles of the converged samples)
and ``plots/*.png`` (``write_plots``: histograms of cost, peak disturbance and iterations; cost
against the initial momenta) into ``result.out``. ``result`` is a
:class:`jaxdetumble.montecarlo.StudyResult`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jaxdetumble.solution import BOUND_GROUPS
from jaxdetumble.status import Status

if TYPE_CHECKING:
    from jaxdetumble.montecarlo import StudyResult

PERCENTILES = (0, 1, 5, 50, 95, 99, 100)


def percentiles(table: dict, columns, mask=None) -> list[list]:
    """Rows ``[column, p0, p1, p5, p50, p95, p99, p100, mean]`` over ``mask`` (default all)."""
    rows = []
    for c in columns:
        v = np.asarray(table[c], dtype=float)
        v = v[mask] if mask is not None else v
        v = v[np.isfinite(v)]
        if v.size == 0:
            rows.append([c] + ["n/a"] * (len(PERCENTILES) + 1))
            continue
        rows.append([c] + [f"{x:.4g}" for x in np.percentile(v, PERCENTILES)] + [f"{v.mean():.4g}"])
    return rows


def _md_table(head, rows):
    lines = ["| " + " | ".join(map(str, head)) + " |", "|" + "---|" * len(head)]
    return lines + ["| " + " | ".join(map(str, r)) + " |" for r in rows]


def write_report(result: StudyResult) -> dict:
    """``report.md`` and the plots in ``result.out``; returns their paths."""
    out = result.out
    t = result.table
    conv = result.converged
    files = write_plots(t, out / "plots")
    cfg = result.config
    lines = [
        f"# Monte-Carlo study: {result.n} samples, scenario {cfg['scenario_name']!r}",
        "",
        f"- distribution: v0 uniform in |v0| <= 0.15 m/s, omega0 uniform in |omega0| <= 0.1 rad/s"
        f"{'; mass +-20 %, inertia moments +-20 % about random principal axes' if cfg['uncertainty'] else ''}"
        f"; seed {cfg['seed']}",
        f"- solver: {cfg['method']}, N = {cfg['nodes']} intervals, attitude "
        f"{cfg.get('attitude', 'euler')}; devices: {result.devices}; "
        f"schedule: {result.schedule}",
        f"- this run: {result.n_solved_now} samples solved in {result.solve_seconds:.1f} s "
        f"(+ {result.compile_seconds:.1f} s compile)"
        + (f", {result.n_solved_now / result.solve_seconds:.2f} problems/s"
           if result.n_solved_now and result.solve_seconds > 0 else "")
        + f"; {result.n - result.n_solved_now} resumed from disk"
        + (f"; verification {result.verify_seconds:.1f} s" if result.verify_seconds else ""),
        f"- **converged: {int(conv.sum())} / {result.n} = {100 * result.success_rate:.2f} %**",
    ]
    if "fallback" in t and np.any(t["fallback"]):  # SolverOptions.fallback
        fb = np.asarray(t["fallback"], bool)
        idx = [int(i) for i in np.asarray(t["index"])[fb]]
        lines.append(f"- solved again by the SQP fallback (the augmented Lagrangian ended "
                     f"MAX_ITERATIONS or STALLED, or converged on a slow motion): {len(idx)}, of "
                     f"which {int(np.sum(fb & conv))} "
                     f"converged -- samples {idx[:50]}{' ...' if len(idx) > 50 else ''}")
    if result.verify_note:
        lines.append(f"- verification: **unavailable** -- {result.verify_note}")
    lines += ["", "## Status", ""]
    codes, counts = np.unique(t["status"], return_counts=True)
    lines += _md_table(["status", "count", "message"],
                       [[Status(int(c)).name, int(k), Status(int(c)).message] for c, k in zip(codes, counts)])
    if "sim_status" in t:
        sim = np.asarray(t["sim_status"])
        done = sim >= 0
        bad = [int(i) for i in np.asarray(t["index"])[done & (sim != 0)]]
        lines += ["", "## Verification (MJX, held base)", "",
                  f"- simulated: {int(done.sum())} converged plans; status ok: "
                  f"{int(np.sum(done & (sim == 0)))}; flagged (VerifyStatus bits set): {len(bad)}"
                  + (f" -- samples {bad[:50]}{' ...' if len(bad) > 50 else ''}" if bad else "")]
    fails = result.failures()
    lines += ["", f"## Non-converged samples ({len(fails)})", ""]
    if fails:
        lines += _md_table(
            ["index", "status", "v0 (m/s)", "omega0 (rad/s)", "GN its", "max defect", "KKT"],
            [[f["index"], f["status"], format_vec(f["v0"]), format_vec(f["omega0"]), f["gn_iterations"],
              f"{f['max_defect']:.2e}", f"{f['stationarity']:.2e}"] for f in fails])
        lines += ["", "Messages: " + "; ".join(f"{s}: {Status[s].message}" for s in
                                               sorted({f['status'] for f in fails}))]
    else:
        lines.append("none")
    cols = ["cost", "T", "peak_force", "peak_torque", "gn_iterations", "outer_iterations",
            "linear_momentum", "angular_momentum", "angular_momentum_base"]
    cols = [k for k in cols if k in t] + [k for k in t if _summary_column(k)]
    lines += ["", "## Percentiles (converged samples)", ""]
    lines += _md_table(["quantity"] + [f"p{p}" for p in PERCENTILES] + ["mean"],
                       percentiles(t, cols, conv))
    lines += ["", "Units: cost N^2 s (+ s for w1 T), T s, force N, torque N m, momenta SI."]
    lines += _active_bounds_section(t, conv)
    lines += ["", "## Plots", ""]
    lines += [f"![{p.stem}](plots/{p.name})" for p in files.values()]
    lines += ["", "## Files", "", "- `samples.csv`: one row per sample; `trajectories.npz`: "
              "t, T, states, controls, disturbance; `chunks/`: everything per chunk (incl. "
              "multipliers and the per-sample scenario)."]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return {"report": path, **files}


def _active_bounds_section(table: dict, conv) -> list[str]:
    """Which bounds of the box bind at the optimum, and what they cost the solver: per group,
    the converged samples with a node on a bound and the solver steps with and without."""
    groups = [g for g in BOUND_GROUPS if f"active_{g}" in table]
    conv = np.asarray(conv, bool)
    if not groups or not conv.any():
        return []
    its = np.asarray(table["gn_iterations"])[conv]
    rows = []
    for g in groups:
        nodes = np.asarray(table[f"active_{g}"])[conv]
        on = nodes > 0
        mean = lambda a: f"{a.mean():.1f}" if a.size else "--"  # noqa: E731
        rows.append([g, f"{int(on.sum())} ({100 * on.mean():.1f} %)", mean(nodes[on]),
                     mean(its[on]), mean(its[~on])])
    return ["", "## Active bounds (converged samples)", "",
            *_md_table(["bound group", "samples with a node on a bound", "nodes on a bound (mean, those samples)",
                        "solver steps (mean), with", "solver steps (mean), without"], rows)]


def _summary_column(name):
    """A simulated summary worth a percentile row: scalars, and the first two entries of
    vectors (the [linear, angular] / [force, torque] pairs), not the status bit sets."""
    if not name.startswith("sim_") or name in ("sim_status", "sim_plan_status"):
        return False
    tail = name.rsplit("_", 1)[-1]
    return not tail.isdigit() or int(tail) < 2


def format_vec(v) -> str:
    """A vector as ``[+0.0123, ...]``."""
    return "[" + ", ".join(f"{x:+.4f}" for x in v) + "]"


def write_plots(table: dict, directory: Path) -> dict:
    """Histograms of cost, peak disturbance and iterations; cost against the momenta."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir(parents=True, exist_ok=True)
    conv = table["converged"].astype(bool)
    files = {}

    def save(fig, name):
        fig.tight_layout()
        path = directory / f"{name}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        files[name] = path

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.hist(table["cost"][conv], bins=50)
    ax.set(xlabel="cost Gamma", ylabel="samples", title="Cost (converged)")
    save(fig, "cost_hist")

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    axes[0].hist(table["peak_force"][conv], bins=50)
    axes[0].set(xlabel="peak |f_dis| (N)", ylabel="samples", title="Peak base force")
    axes[1].hist(table["peak_torque"][conv], bins=50)
    axes[1].set(xlabel="peak |tau_dis| (N m)", title="Peak base torque")
    save(fig, "disturbance_hist")

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.5), sharey=True)
    for ax, key, label in ((axes[0], "angular_momentum", "|I_w omega0|, about the CoM (kg m^2/s)"),
                           (axes[1], "angular_momentum_base", "|p0 x m v0 + I_w omega0|, about "
                            "the base (kg m^2/s)"),
                           (axes[2], "linear_momentum", "|m v0| (kg m/s)")):
        ax.scatter(table[key][conv], table["cost"][conv], s=4, alpha=0.5, label="converged")
        if (~conv).any():
            ax.scatter(table[key][~conv], table["cost"][~conv], s=20, marker="x", c="r",
                       label="not converged")
        ax.set(xlabel=label)
    axes[0].set(ylabel="cost Gamma")
    axes[0].legend(loc="upper left")
    save(fig, "cost_vs_momentum")

    fig, ax = plt.subplots(figsize=(5, 3.5))
    it = table["gn_iterations"]
    ax.hist(it, bins=np.arange(0, int(np.max(it)) + 6, 5))
    ax.set(xlabel="solver steps (Gauss-Newton or SQP; a fallback's: both solves')",
           ylabel="samples", title="Solver iterations")
    save(fig, "iterations_hist")
    return files
