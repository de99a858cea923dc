"""Robustness maps, heatmaps, trade-offs and histograms of a sweep, written atomically.

Report conventions: values in their display unit (errors in mm), the unit on every
axis; a log axis where the data span more than a decade, the same scale on every
panel that is compared; categorical grid points as markers, never joined by lines;
the tolerance drawn where the metric is the steady-state error; legends off the data.
"""

from __future__ import annotations

import os

import matplotlib.cm
import matplotlib.colors
import numpy as np

from ..metrics import display
from ..plotting import pyplot, save_figure
from .config import grid_points
from .summary import aggregate, grid_value, point_text

FORMATS = ("png", "svg", "pdf")
MARKERS = (".", "x", "+", "^", "s", "v", "d", "*")
# A trade-off's conditions, one shape each (filled: the law's colour; a ring: on its front).
CONDITION_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
LINESTYLES = ("-", "--", ":", "-.")
MAX_ANNOTATED = (10, 16)  # heatmap columns and rows up to which each cell shows its number
MAX_FRONT_ENTRIES = 8  # conditions a trade-off figure names in its legend, one front each
MAX_GAIN_LABELS = 24  # points of a trade-off figure labelled with their gains


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in name)


def _spans_decades(v) -> bool:
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    return bool(v.size and v.min() > 0 and v.max() > 10 * v.min())


def _label(key: str) -> str:
    from ..scenarios import META

    unit = META.get(key, ("-",))[0]
    return f"{key} [{unit}]" if unit not in ("-", "") else key


class _Plot:
    """What every figure of a sweep reads: the config, the results' columns, the metric with its
    display scale and unit, the masks, the colours and legend names, and where figures go."""

    def __init__(self, cfg, table, out_dir: str, fmt: str):
        self.plt, self.cfg, self.fmt = pyplot(), cfg, fmt
        self.d = os.path.join(out_dir, "plots")
        self.cols = {n: np.asarray(table.column(n).to_pylist()) for n in table.column_names}
        self.m = cfg.metric
        self.scale, self.unit = display(self.m)
        self.div = self.cols["diverged"].astype(bool)
        self.ok = ~self.div
        self.y_all = np.array([np.nan if v is None else v for v in self.cols[self.m]], float) * self.scale
        self.log = _spans_decades(self.y_all[self.ok])
        self.tol = cfg.tolerance * self.scale if self.m == "max_abs_error_ss" else None
        self.colors = {c: f"C{i}" for i, c in enumerate(cfg.controllers)}
        self.names = legend_names(cfg)
        self.written = []

    def finish(self, fig, ax, name, title):
        ax.set_title(title)
        if self.tol is not None:
            ax.axhline(self.tol, color="k", ls="--", lw=0.8, label=f"tolerance {self.tol:g} {self.unit}")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
        fig.tight_layout()
        self.save(fig, name)

    def save(self, fig, name):
        path = os.path.join(self.d, f"{name}.{self.fmt}")
        save_figure(fig, path)
        self.plt.close(fig)
        self.written.append(path)


def make_plots(cfg, table, out_dir: str, fmt: str = "png") -> list[str]:
    """Every figure of a sweep (the README lists them); returns their paths."""
    P = _Plot(cfg, table, out_dir, fmt)
    for key in cfg.swept_keys:
        _map(P, key)
    if len(cfg.grid) == 2:
        _heatmap(P)
    _tradeoff(P)
    _histogram(P)
    return P.written


def _map(P, key: str) -> None:
    """``map_<key>``: the metric against one swept key, per law."""
    fig, ax = P.plt.subplots(figsize=(8, 4.5))
    categorical = not np.issubdtype(P.cols[key].dtype, np.number)
    for ci, ctrl in enumerate(P.cfg.controllers):
        mine = P.cols["controller"] == ctrl
        nd = int(np.sum(P.div & mine))
        tag = f" ({nd} diverged)" if nd else ""
        if key in P.cfg.grid:
            levels = list(dict.fromkeys(P.cols[key][mine].tolist()))
            q = [np.nanquantile(P.y_all[P.ok & mine & (P.cols[key] == lv)], [0.5, min(P.cfg.quantiles),
                                                                       max(P.cfg.quantiles)])
                 if np.any(P.ok & mine & (P.cols[key] == lv)) else [np.nan] * 3 for lv in levels]
            q = np.asarray(q)
            if categorical:
                # Markers side by side per category: categories have no order to draw a line along.
                x = np.arange(len(levels)) + (ci - (len(P.cfg.controllers) - 1) / 2) * 0.12
                ax.errorbar(x, q[:, 0], yerr=[q[:, 0] - q[:, 1], q[:, 2] - q[:, 0]], fmt="o",
                            color=P.colors[ctrl], capsize=3, label=f"{P.names[ctrl]}{tag}")
                ax.set_xticks(range(len(levels)), levels)
            else:
                x = np.asarray(levels, float)
                ax.plot(x, q[:, 0], "o-", color=P.colors[ctrl], label=f"{P.names[ctrl]} median{tag}")
                ax.fill_between(x, q[:, 1], q[:, 2], color=P.colors[ctrl], alpha=0.15)
        else:
            # Grid points marked by their own marker shape, so that they stay apart.
            gp = P.cols["sample_id"] // P.cfg.n_samples
            points = np.unique(gp)
            if categorical:
                # A drawn category (a choice of disturbance.kind) sits at its index, each law beside the others.
                levels = sorted(set(P.cols[key].tolist()))
                xs = np.array([levels.index(v) for v in P.cols[key].tolist()], float) + \
                    (ci - (len(P.cfg.controllers) - 1) / 2) * 0.12
                ax.set_xticks(range(len(levels)), levels)
            else:
                xs = P.cols[key].astype(float)
            # A marker shape per grid point while the legend can name them; past that, pooled.
            pooled = len(points) > MAX_FRONT_ENTRIES
            for gi, g in enumerate(points):
                sel = P.ok & mine & (gp == g)
                ax.plot(xs[sel], P.y_all[sel], "." if pooled else MARKERS[gi % len(MARKERS)], ms=3,
                        alpha=0.6, color=P.colors[ctrl], label=f"{P.names[ctrl]}{tag}" if gi == 0 else None)
            if len(points) > 1 and ci == len(P.cfg.controllers) - 1:
                if pooled:
                    ax.plot([], [], ".", color="grey", label=f"{len(points)} grid points, pooled")
                for gi, pt in enumerate(grid_points(P.cfg) if not pooled else ()):
                    ax.plot([], [], MARKERS[gi % len(MARKERS)], color="grey",
                            label=point_text(pt))
    if not categorical and _spans_decades(P.cols[key].astype(float)):
        ax.set_xscale("log")  # a geometric grid (gains, bandwidths) crowds its low end on a linear axis
    ax.set_xlabel(_label(key))
    ax.set_ylabel(f"{P.m} [{P.unit}]")
    if P.log:
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    band = "" if key not in P.cfg.grid else f" (median, band/bars q{min(P.cfg.quantiles):g}-q{max(P.cfg.quantiles):g})"
    P.finish(fig, ax, f"map_{_safe(key)}", f"{P.m} against {key}{band}")


def _log_ticks(axis) -> None:
    """A log colour bar's labels at 1, 2 and 5 of each decade, in plain numbers: matplotlib's
    own label every minor tick of a short log range, and they overlap."""
    import matplotlib.ticker as mticker

    axis.set_major_locator(mticker.LogLocator(subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(mticker.FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(mticker.NullFormatter())


def _heatmap(P) -> None:
    """``heatmap``: a 2-D grid's aggregate per cell, one panel per law on one colour scale."""
    kx, ky = list(P.cfg.grid)
    xs, ys = P.cfg.grid[kx], P.cfg.grid[ky]
    n = len(P.cfg.controllers)
    fig, axes = P.plt.subplots(1, n, figsize=(4.8 * n + 1, 4.4), squeeze=False)
    Zs = []
    for ctrl in P.cfg.controllers:
        Z = np.full((len(ys), len(xs)), np.nan)
        for i, yv in enumerate(ys):
            for j, xv in enumerate(xs):
                sel = (P.cols["controller"] == ctrl) & (P.cols[kx] == xv) & (P.cols[ky] == yv)
                if sel.any():
                    Z[i, j] = aggregate(P.y_all[sel], P.div[sel], P.cfg.aggregate)
        Zs.append(Z)
    fin = np.concatenate([Z[np.isfinite(Z)] for Z in Zs]) if Zs else np.array([])
    # One colour scale for every panel, P.log when the maps span decades.
    if fin.size:
        norm = (matplotlib.colors.LogNorm(fin.min(), fin.max()) if _spans_decades(fin)
                else matplotlib.colors.Normalize(fin.min(), fin.max()))
    else:
        norm = None
    # A cell's number needs about four characters at 7 pt: past MAX_ANNOTATED columns (rows)
    # they run into each other, and the colour bar and summary.md give the values.
    numbers = len(xs) <= MAX_ANNOTATED[0] and len(ys) <= MAX_ANNOTATED[1]
    for ax, ctrl, Z in zip(axes[0], P.cfg.controllers, Zs):
        im = ax.imshow(np.ma.masked_invalid(Z), origin="lower", aspect="auto", cmap="viridis", norm=norm)
        for i in range(len(ys)):
            for j in range(len(xs)):
                if np.isfinite(Z[i, j]) and numbers:
                    rgb = im.cmap(im.norm(Z[i, j]))[:3]
                    ax.text(j, i, f"{Z[i, j]:.3g}", ha="center", va="center", fontsize=7,
                            color="k" if sum(rgb) > 1.5 else "w")
                elif Z[i, j] == np.inf:
                    ax.text(j, i, "div." if numbers else "x", ha="center", va="center", fontsize=7, color="r")
        ax.set_xticks(range(len(xs)), [grid_value(v) for v in xs], rotation=45)
        ax.set_yticks(range(len(ys)), [grid_value(v) for v in ys])
        ax.set_xlabel(_label(kx))
        if ax is axes[0][0]:
            ax.set_ylabel(_label(ky))
        else:
            ax.tick_params(labelleft=False)  # the rows are the first panel's; its labels name them
        ax.set_title(f"{ctrl}: {P.cfg.aggregate} {P.m} [{P.unit}]")
    cb = fig.colorbar(im, ax=list(axes[0]), label=f"{P.cfg.aggregate} {P.m} [{P.unit}]" + (
        f" ({'div.' if numbers else 'x'}: a rollout diverged)" if P.cfg.aggregate in ("max", "cvar") else ""))
    if isinstance(norm, matplotlib.colors.LogNorm):
        _log_ticks(cb.ax.yaxis)
    P.save(fig, "heatmap")


def _histogram(P) -> None:
    """``histogram``: the metric's distribution per law."""
    fig, ax = P.plt.subplots(figsize=(8, 4.5))
    vals = P.y_all[P.ok]
    vals = vals[np.isfinite(vals)]
    logx = _spans_decades(vals)
    bins = np.geomspace(vals.min(), vals.max() * 1.0001, 40) if logx else 40
    for ctrl in P.cfg.controllers:
        sel = P.ok & (P.cols["controller"] == ctrl)
        v = P.y_all[sel]
        ax.hist(v[np.isfinite(v)], bins=bins, alpha=0.5, color=P.colors[ctrl], label=P.names[ctrl])
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel(f"{P.m} [{P.unit}]")
    ax.set_ylabel("rollouts")
    if P.tol is not None:
        ax.axvline(P.tol, color="k", ls="--", lw=0.8, label=f"tolerance {P.tol:g} {P.unit}")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    ax.set_title(f"distribution of {P.m} ({int(P.div.sum())} diverged, not shown)")
    fig.tight_layout()
    P.save(fig, "histogram")


GAIN_SECTIONS = ("controller", "observer")


def _tradeoff(P) -> bool:
    """The error against the chattering the valve sees (``chattering_valve``, raw ``chattering``
    where a sweep lacks it): one point per grid point and law, each labelled with its gains
    (the grid's controller and observer keys), and one Pareto front per condition (the grid's
    other keys): points of different conditions are never joined."""
    plt, cfg, cols, ok, y_all, m, unit, log = P.plt, P.cfg, P.cols, P.ok, P.y_all, P.m, P.unit, P.log
    colors, names = P.colors, P.names
    other = next((c for c in ("chattering_valve", "chattering") if c in cols and c != m), "control_effort")
    if other not in cols:
        return False
    fig, ax = plt.subplots(figsize=(8.5, 5))
    oscale, ounit = display(other)
    yo = np.array([np.nan if v is None else v for v in cols[other]], float) * oscale
    gp = cols["sample_id"] // cfg.n_samples
    points = grid_points(cfg)
    gains = [k for k in cfg.grid if k.split(".")[0] in GAIN_SECTIONS]
    conds = [k for k in cfg.grid if k not in gains]
    cond_of = [tuple(pt.get(k) for k in conds) for pt in points] or [()]
    order = list(dict.fromkeys(cond_of))
    # Past a few conditions a legend entry each is unreadable (100 delays made a legend taller
    # than the figure): the fronts take a colour scale instead, a colour bar where one numeric
    # key is the condition. Up to there each condition has its shape, so that a point off every
    # front still tells its condition.
    many = len(order) > MAX_FRONT_ENTRIES
    shape = {c: "o" if many else CONDITION_MARKERS[i] for i, c in enumerate(order)}
    by_cond: dict = {c: [] for c in order}
    tags = []  # (x, y, text, colour): each point's gains, drawn once the fronts are known
    for ctrl in cfg.controllers:
        for g in np.unique(gp):
            sel = ok & (cols["controller"] == ctrl) & (gp == g)
            if not sel.any():
                continue
            x, y = float(np.median(yo[sel])), float(np.median(y_all[sel]))
            pt = points[int(g)] if points else {}
            cond = cond_of[int(g)] if points else ()
            by_cond[cond].append((x, y))
            ax.plot([x], [y], shape[cond], color=colors[ctrl])
            if gains:
                tags.append((x, y, ", ".join(f"{k.split('.')[1]}={grid_value(pt[k])}" for k in gains), colors[ctrl]))
        # The law's legend entry: its colour alone where the shapes are the conditions'.
        ax.plot([], [], *(["-"] if len(order) > 1 and not many else ["o"]), lw=6, color=colors[ctrl],
                label=names[ctrl])
    by_cond = {c: pts for c, pts in by_cond.items() if pts}
    scale = None
    if many and len(conds) == 1 and all(isinstance(c[0], (int, float)) for c in by_cond):
        vals = [float(c[0]) for c in by_cond]
        kind = matplotlib.colors.LogNorm if _spans_decades(vals) else matplotlib.colors.Normalize
        norm = kind(min(vals), max(vals))
        scale = matplotlib.cm.ScalarMappable(norm, "viridis")
    on_front = set()
    for ci, (cond, pts) in enumerate(by_cond.items()):
        F = np.asarray(pts)
        front = [p for p in F if not np.any((F[:, 0] <= p[0]) & (F[:, 1] <= p[1]) & np.any(F != p, axis=1))]
        front = np.asarray(sorted(map(tuple, front)))
        on_front |= set(map(tuple, front))
        label = "Pareto front" + (f" ({point_text(dict(zip(conds, cond)))})" if conds else "")
        style = dict(ls=LINESTYLES[ci % len(LINESTYLES)], color="k", alpha=0.6, label=label)
        if many:
            color = scale.to_rgba(float(cond[0])) if scale is not None else "k"
            style = dict(ls="-", color=color, alpha=0.6 if scale is not None else 0.3,
                         label=f"Pareto fronts, one per condition ({len(by_cond)})" if ci == 0 else None)
        # Rings on the front's points, so that a front of one point (one law dominating) shows too.
        ax.plot(front[:, 0], front[:, 1], lw=1, marker=shape[cond], mfc="none", ms=10, **style)
    if scale is not None:
        # Below the axes: the legend holds the right-hand side.
        cb = fig.colorbar(scale, ax=ax, location="bottom", pad=0.16, fraction=0.05, aspect=40)
        cb.set_label(f"front's {_label(conds[0])}")
        if isinstance(scale.norm, matplotlib.colors.LogNorm):
            _log_ticks(cb.ax.xaxis)
    # Every point's gains while they stay legible, else the fronts' only, else none (450 labels,
    # a 15 x 15 grid of two laws, covered the data); summary.md has every point.
    if len(tags) > MAX_GAIN_LABELS:
        tags = [t for t in tags if (t[0], t[1]) in on_front]
    if len(tags) > MAX_GAIN_LABELS:
        tags = []
    for x, y, text, color in tags:
        ax.annotate(text, (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points", color=color)
    allx = np.asarray([p[0] for pts in by_cond.values() for p in pts])
    if allx.size and _spans_decades(allx):
        ax.set_xscale("log")
    if log:
        ax.set_yscale("log")
    ax.set_xlabel(f"median {other} [{ounit}]")
    ax.set_ylabel(f"median {m} [{unit}]")
    ax.grid(alpha=0.3)
    P.finish(fig, ax, "tradeoff", f"{m} against {other}: one point per grid point and law, a front per condition")
    return True


def legend_names(cfg) -> dict:
    """Each law's legend entry: its name and the gains it ran with (``*``: untuned default)."""
    from ..show import gains_text, law_gains

    import textwrap

    return {c: c + "\n" + textwrap.fill(f"({gains_text(law_gains(cfg.scenario, c, cfg.fixed, tuple(cfg.swept_keys)))})",
                                        34, subsequent_indent=" ")
            for c in cfg.controllers}
