"""Robustness maps and histograms of a sweep (PNG, written atomically)."""

from __future__ import annotations

import os

import matplotlib.colors
import numpy as np

from ..plotting import pyplot, save_figure


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in name)


def make_plots(cfg, table, out_dir: str) -> list[str]:
    plt = pyplot()
    d = os.path.join(out_dir, "plots")
    cols = {n: np.asarray(table.column(n).to_pylist()) for n in table.column_names}
    m = cfg.metric
    ok = ~cols["diverged"].astype(bool)
    written = []
    for key in cfg.swept_keys:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for ctrl in cfg.controllers:
            sel = ok & (cols["controller"] == ctrl)
            x = cols[key][sel]
            y = cols[m][sel].astype(float)
            if key in cfg.grid:
                levels = list(dict.fromkeys(cols[key][cols["controller"] == ctrl].tolist()))
                means = [np.mean(y[x == lv]) if np.any(x == lv) else np.nan for lv in levels]
                pos = levels if cols[key].dtype != object else range(len(levels))
                ax.plot(pos, means, "o-", label=f"{ctrl} (mean)")
                if cols[key].dtype == object:
                    ax.set_xticks(range(len(levels)), levels)
            else:
                ax.plot(x, y, ".", ms=3, alpha=0.6, label=ctrl)
        ax.set_xlabel(key)
        ax.set_ylabel(m)
        if np.all(cols[m][ok].astype(float) > 0):
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend()
        ax.set_title(f"{cfg.name}: {m} against {key}")
        fig.tight_layout()
        path = os.path.join(d, f"map_{_safe(key)}.png")
        save_figure(fig, path)
        plt.close(fig)
        written.append(path)
    if len(cfg.grid) == 2:
        kx, ky = list(cfg.grid)
        xs, ys = cfg.grid[kx], cfg.grid[ky]
        fig, axes = plt.subplots(1, len(cfg.controllers), figsize=(5 * len(cfg.controllers), 4.2), squeeze=False)
        for ax, ctrl in zip(axes[0], cfg.controllers):
            Z = np.full((len(ys), len(xs)), np.nan)
            for i, yv in enumerate(ys):
                for j, xv in enumerate(xs):
                    sel = ok & (cols["controller"] == ctrl) & (cols[kx] == xv) & (cols[ky] == yv)
                    if sel.any():
                        Z[i, j] = np.mean(cols[m][sel].astype(float))
            fin = Z[np.isfinite(Z)]
            # Colour on a log scale when the map spans decades (noise against bandwidth does).
            log = fin.size and fin.min() > 0 and fin.max() > 100 * fin.min()
            norm = matplotlib.colors.LogNorm(fin.min(), fin.max()) if log else None
            im = ax.imshow(Z, origin="lower", aspect="auto", cmap="viridis", norm=norm)
            ax.set_xticks(range(len(xs)), [f"{v:g}" if not isinstance(v, str) else v for v in xs], rotation=45)
            ax.set_yticks(range(len(ys)), [f"{v:g}" if not isinstance(v, str) else v for v in ys])
            ax.set_xlabel(kx)
            ax.set_ylabel(ky)
            ax.set_title(f"{ctrl}: mean {m}")
            fig.colorbar(im, ax=ax)
        fig.tight_layout()
        path = os.path.join(d, "heatmap.png")
        save_figure(fig, path)
        plt.close(fig)
        written.append(path)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    vals = cols[m][ok].astype(float)
    logx = vals.size and np.all(vals > 0)
    bins = np.geomspace(vals.min(), vals.max() * 1.0001, 40) if logx and vals.min() < vals.max() else 40
    for ctrl in cfg.controllers:
        sel = ok & (cols["controller"] == ctrl)
        ax.hist(cols[m][sel].astype(float), bins=bins, alpha=0.5, label=ctrl)
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel(m)
    ax.set_ylabel("rollouts")
    ax.legend()
    ax.set_title(f"{cfg.name}: distribution of {m} (diverged excluded)")
    fig.tight_layout()
    path = os.path.join(d, "histogram.png")
    save_figure(fig, path)
    plt.close(fig)
    written.append(path)
    return written
