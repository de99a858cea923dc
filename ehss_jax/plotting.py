"""Figures in the style of the thesis: position vs reference, error, current, pressure."""

from __future__ import annotations

import io

import numpy as np

from ._io import atomic_write_bytes


def save_figure(fig, path: str) -> None:
    """Render to memory, then write atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, dpi=110, format="png")
    atomic_write_bytes(path, buf.getvalue())


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trajectory(traj, title: str, path: str) -> None:
    plt = pyplot()
    t = np.asarray(traj.t)
    x = np.asarray(traj.x)
    r = np.asarray(traj.r)
    u = np.asarray(traj.u)
    fig, ax = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    ax[0].plot(t, r, "k--", lw=1, label="reference r")
    ax[0].plot(t, x[:, 2], lw=1.2, label="position x3")
    ax[0].set_ylabel("position [m]")
    ax[0].legend(loc="best")
    ax[1].plot(t, (x[:, 2] - r) * 1e3, lw=1)
    ax[1].set_ylabel("error e = x3 - r [mm]")
    ax[2].plot(t, u * 1e3, lw=0.8)
    ax[2].set_ylabel("valve current u [mA]")
    ax[3].plot(t, x[:, 0] / 1e5, lw=1)
    ax[3].set_ylabel("load pressure x1 [bar]")
    ax[3].set_xlabel("time [s]")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
