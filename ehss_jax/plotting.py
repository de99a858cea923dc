"""Figures in the style of the thesis: position vs reference, error, current, pressure."""

from __future__ import annotations

import io

import numpy as np

from ._io import atomic_write_bytes


# Raster resolution of every figure [dots per inch]: print quality by default; a command's
# --dpi sets it (set_dpi) before it draws anything.
DPI = [300]
DPI_RANGE = (50, 1200)


def set_dpi(dpi: int | None) -> None:
    if dpi is not None:
        DPI[0] = int(dpi)


def save_figure(fig, path: str) -> None:
    """Render to memory in the format of the path's extension (PNG at :data:`DPI`), then write
    atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, dpi=DPI[0], format=path.rsplit(".", 1)[-1].lower(), bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trajectory(traj, title: str, path: str) -> None:
    """Position and reference, error, current (with a valve that has dynamics or a delay, the
    valve's current beside the law's), pressure; with an observer also the velocity, each state
    drawn true against estimated; with adaptation, the estimates."""
    plt = pyplot()
    t = np.asarray(traj.t)
    x = np.asarray(traj.x)
    r = np.asarray(traj.r)
    u = np.asarray(traj.u)
    xh = None if traj.x_hat is None else np.asarray(traj.x_hat)
    th = None if traj.theta is None else np.asarray(traj.theta)
    rows = 4 + (xh is not None) + (th is not None)
    fig, ax = plt.subplots(rows, 1, figsize=(8, 2.25 * rows), sharex=True)
    ax[0].plot(t, r, "k--", lw=1, label="reference r")
    ax[0].plot(t, x[:, 2], lw=1.2, label="position x3")
    if xh is not None:
        ax[0].plot(t, xh[:, 2], ":", lw=1.2, label="estimate z1")
    ax[0].set_ylabel("position [m]")
    ax[0].legend(loc="best")
    ax[1].plot(t, (x[:, 2] - r) * 1e3, lw=1)
    ax[1].set_ylabel("error e = x3 - r [mm]")
    ax[2].plot(t, u * 1e3, lw=0.8, label="the law's u")
    if traj.i is not None:
        ax[2].plot(t, np.asarray(traj.i) * 1e3, lw=1, label="at the valve i")
        ax[2].legend(loc="best")
    ax[2].set_ylabel("valve current u [mA]")
    ax[3].plot(t, x[:, 0] / 1e5, lw=1, label="true x1")
    if xh is not None:
        ax[3].plot(t, xh[:, 0] / 1e5, ":", lw=1.2, label="estimate z3")
        ax[3].legend(loc="best")
    ax[3].set_ylabel("load pressure [bar]")
    i = 4
    if xh is not None:
        ax[i].plot(t, x[:, 1], lw=1, label="true x2")
        ax[i].plot(t, xh[:, 1], ":", lw=1.2, label="estimate z2")
        ax[i].set_ylabel("velocity [m/s]")
        ax[i].legend(loc="best")
        i += 1
    if th is not None:
        # Estimates differ by orders of magnitude: each relative to its own largest value.
        scale = np.max(np.abs(th), axis=0)
        scale = np.where(scale > 0, scale, 1.0)
        for j in range(th.shape[1]):
            ax[i].plot(t, th[:, j] / scale[j], lw=1, label=f"theta[{j}] / {scale[j]:.3g}")
        ax[i].set_ylabel("estimate / max|estimate|")
        ax[i].legend(loc="best", fontsize=7, ncol=min(th.shape[1], 5))
    ax[-1].set_xlabel("time [s]")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
