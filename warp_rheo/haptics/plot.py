"""``haptic_force.png``: what the device felt, textured against untextured.

Three panels over time, one line style per run (textured solid, untextured dashed): the magnitude of
the force sent to the device (and, thin, the raw coupling force before the safety clamp); the lateral
force, i.e. the horizontal components ``F_x`` (the slide direction of ``press_slide``) and ``F_z``; and the
heights of the device target and of the proxy (world), so the press is visible. Script phases are
shaded. matplotlib is imported inside the function (Agg backend).
"""

from __future__ import annotations

__all__ = ["plot_force", "plot_cut"]


def plot_force(path, runs: dict, phases=(), title: str = "", max_force: float | None = None) -> None:
    """Write the figure.

    Args:
        path: PNG path.
        runs: label -> (trace rows, columns), e.g. ``{"textured": (rows, TRACE_COLUMNS), ...}``.
        phases: ``(name, t_start, t_end)`` to shade (the script's phases).
        title: figure title.
        max_force: [N] device limit, drawn as a line.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    styles = {0: ("tab:red", "-"), 1: ("tab:blue", "--"), 2: ("tab:green", ":")}
    fig, axes = plt.subplots(3, 1, figsize=(10, 9), sharex=True, gridspec_kw={"height_ratios": [1.1, 1.3, 0.9]})
    shade = {"press": "#e8e8f8", "slide": "#fdf0d8", "release": "#e8f4e8"}
    for ax in axes:
        for name, a, b in phases:
            if name in shade:
                ax.axvspan(a, b, color=shade[name], lw=0, zorder=0)
        ax.grid(alpha=0.3)
    if phases:
        for name, a, b in phases:
            if name in shade:
                axes[0].text((a + b) / 2, 1.0, name, transform=axes[0].get_xaxis_transform(), ha="center",
                             va="bottom", fontsize=8, color="0.35")
    for i, (label, (rows, cols)) in enumerate(runs.items()):
        C = cols.index
        color, ls = styles.get(i, ("k", "-"))
        t = rows[:, C("t")]
        f = rows[:, [C("fx"), C("fy"), C("fz")]]
        raw = rows[:, [C("raw_fx"), C("raw_fy"), C("raw_fz")]]
        axes[0].plot(t, np.linalg.norm(f, axis=1), color=color, ls=ls, lw=1.6, label=f"{label}: |F| sent")
        axes[0].plot(t, np.linalg.norm(raw, axis=1), color=color, ls=ls, lw=0.6, alpha=0.5,
                     label=f"{label}: |F_vc| before clamp")
        axes[1].plot(t, f[:, 0], color=color, ls=ls, lw=1.6, label=f"{label}: F_x (slide direction)")
        axes[1].plot(t, f[:, 2], color=color, ls=ls, lw=0.8, alpha=0.6, label=f"{label}: F_z")
        axes[2].plot(t, rows[:, C("target_y")], color=color, ls=ls, lw=0.8, alpha=0.6,
                     label=f"{label}: device target y")
        axes[2].plot(t, rows[:, C("proxy_y")], color=color, ls=ls, lw=1.6, label=f"{label}: proxy y")
    if max_force:
        axes[0].axhline(max_force, color="0.3", lw=0.8, ls="-.", label=f"device limit {max_force:g} N")
        axes[0].set_ylim(0, max_force * 1.6)
    axes[0].set_ylabel("force magnitude [N]")
    axes[1].axhline(0, color="0.5", lw=0.6)
    axes[1].set_ylabel("lateral force on device [N]")
    axes[2].set_ylabel("height [m] (world)")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.legend(fontsize=7, loc="upper left", ncol=2, framealpha=0.8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_cut(path, rows, cols, solver, solver_cols, phases=(), title: str = "", max_force: float | None = None) -> None:
    """Haptic cutting's figure (``[haptic] tool = "blade"``): the force sent to the device and the cutting force
    before safety; its vertical component (the stroke's axis; negative is down, positive resists a downward cut);
    the blade centre's height; and the energy cut and edges broken so far (the solver log)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    C, S = cols.index, solver_cols.index
    fig, axes = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    shade = {"cut": "#fdf0d8", "release": "#e8f4e8", "settle": "#e8e8f8"}
    for ax in axes:
        for name, a, b in phases:
            if name in shade:
                ax.axvspan(a, b, color=shade[name], lw=0, zorder=0)
        ax.grid(alpha=0.3)
    for name, a, b in phases:
        if name in shade:
            axes[0].text((a + b) / 2, 1.0, name, transform=axes[0].get_xaxis_transform(), ha="center", va="bottom",
                         fontsize=8, color="0.35")
    t = rows[:, C("t")]
    f = rows[:, [C("fx"), C("fy"), C("fz")]]
    raw = rows[:, [C("raw_fx"), C("raw_fy"), C("raw_fz")]]
    axes[0].plot(t, np.linalg.norm(raw, axis=1), color="tab:orange", lw=0.8, label="|F_cut| before safety")
    axes[0].plot(t, np.linalg.norm(f, axis=1), color="tab:red", lw=1.4, label="|F| sent to the device")
    if max_force:
        axes[0].axhline(max_force, color="0.3", lw=0.8, ls="-.", label=f"device limit {max_force:g} N")
    axes[0].set_ylabel("force [N]")
    axes[1].plot(t, f[:, 1], color="tab:red", lw=1.2, label="F_y sent (resists the downward stroke: > 0)")
    axes[1].plot(t, f[:, 0], color="tab:blue", lw=0.8, alpha=0.7, label="F_x")
    axes[1].plot(t, f[:, 2], color="tab:green", lw=0.8, alpha=0.7, label="F_z")
    axes[1].axhline(0, color="0.5", lw=0.6)
    axes[1].set_ylabel("force on device [N]")
    axes[2].plot(t, rows[:, C("proxy_y")], color="k", lw=1.2, label="blade centre y (solver)")
    axes[2].set_ylabel("height [m] (world)")
    if len(solver):
        ts = solver[:, S("sim_time")]
        axes[3].plot(ts, np.cumsum(solver[:, S("cut_j")]), color="tab:purple", lw=1.4, label="energy cut so far [J]")
        ax2 = axes[3].twinx()
        ax2.plot(ts, solver[:, S("edges_cut")], color="0.4", lw=0.8, ls="--", label="edges broken")
        ax2.set_ylabel("edges broken")
        ax2.legend(fontsize=7, loc="lower right")
    axes[3].set_ylabel("energy [J]")
    axes[3].set_xlabel("time [s]")
    for ax in axes:
        ax.legend(fontsize=7, loc="upper left", framealpha=0.8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
