"""The paper's result figures: target velocities (Fig. 3) and base disturbance (Fig. 4)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _title(solution, what):
    sc = solution.scenario
    form = "" if solution.attitude == "euler" else f", {solution.attitude}"
    return f"{what} ({getattr(sc, 'name', 'scenario')}, {solution.method}{form}, T = {float(solution.T):.2f} s)"


def _two_panels(solution, top, bottom, top_labels, bottom_labels, ylabels, what, path):
    """Two stacked x-y-z panels against time, with units, legends and a title."""
    t = np.asarray(solution.t)
    fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for ax, data, labels, ylabel in zip(axes, (top, bottom), (top_labels, bottom_labels), ylabels):
        for i, label in enumerate(labels):
            ax.plot(t, data[:, i], label=label)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right")
    axes[1].set_xlabel("time (s)")
    axes[0].set_title(_title(solution, what))
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig


def plot_target_velocity(solution, path=None):
    """Paper Fig. 3: the target's linear velocity and angular velocity (inertial) against time."""
    X = np.asarray(solution.states)
    omega = np.asarray(solution.angular_velocity)  # singularity-free in either attitude form
    return _two_panels(solution, X[:, 6:9], omega, [f"$v_{c}$" for c in "xyz"],
                       [rf"$\omega_{c}$" for c in "xyz"],
                       ("linear velocity (m/s)", "angular velocity (rad/s)"), "Target velocity", path)


def plot_disturbance(solution, path=None):
    """Paper Fig. 4: base disturbance force and torque F_dis (eq. 12) against time."""
    F = np.asarray(solution.disturbance)
    return _two_panels(solution, F[:, :3], F[:, 3:], [f"$f_{{dis,{c}}}$" for c in "xyz"],
                       [rf"$\tau_{{dis,{c}}}$" for c in "xyz"],
                       ("disturbance force (N)", "disturbance torque (N m)"), "Base disturbance", path)
