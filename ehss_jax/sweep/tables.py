"""A sweep's summary as report material: ``summary.csv`` (one row per law and grid point) and
``summary.tex`` (a booktabs table of the same rows), both from ``summary.json``'s content."""

from __future__ import annotations

import csv
import io

from ..metrics import display, label


def _point_cols(summary: dict) -> list[str]:
    return list(summary["grid"])


def csv_text(summary: dict) -> str:
    """Per law and grid point: the grid keys, the rollouts and diverged count, P(success) with
    its Wilson 95 % interval, the median saturation and the saturated flag, and per table metric
    its median, outer quantiles and worst case (``diverged`` when a rollout diverged), in SI
    units (the metric's unit in ``ehss_jax.metrics.UNITS``)."""
    qs = summary["quantiles"]
    lo, hi = (min(qs), max(qs)) if qs else (None, None)
    keys = _point_cols(summary)
    head = ["controller", *keys, "rollouts", "diverged", "success", "success_low", "success_high",
            "saturation_fraction_median", "saturated"]
    for m in summary["metrics"]:
        head += [f"{m}_median"] + ([f"{m}_q{lo:g}", f"{m}_q{hi:g}"] if qs else []) + [f"{m}_worst"]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(head)
    for g in summary["groups"]:
        sat = (g["metrics"].get("saturation_fraction") or {}).get("median")
        ci = g.get("success_interval") or ["", ""]
        row = [g["controller"], *[g["point"].get(k) for k in keys], g["rollouts"], g["diverged"],
               g["success_probability"], ci[0], ci[1], "" if sat is None else sat, int(bool(g.get("saturated")))]
        for m in summary["metrics"]:
            st = g["metrics"].get(m) or {}
            row += [st.get("median")] + ([st.get(f"q{lo:g}"), st.get(f"q{hi:g}")] if qs else []) + [st.get("worst")]
        w.writerow(["" if v is None else v for v in row])
    return buf.getvalue()


def _tex(s) -> str:
    return str(s).replace("_", r"\_").replace("%", r"\%")


def _num(v, scale) -> str:
    if isinstance(v, str):
        return r"\textit{" + _tex(v) + "}"
    return "--" if v is None else f"{v * scale:.3g}"


def latex(summary: dict) -> str:
    r"""One booktabs table (``\label{tab:<sweep>-summary}``): per grid point and law the median
    of the sweep's metric with its outer quantiles, its worst case, P(success) with its Wilson
    interval and the median saturation (a dagger: saturated). Needs booktabs and graphicx."""
    m = summary["metric"]
    scale, unit = display(m)
    qs = summary["quantiles"]
    lo, hi = (min(qs), max(qs)) if qs else (None, None)
    keys = _point_cols(summary)
    name = "".join(ch if ch.isalnum() else "-" for ch in summary["name"])
    fit = r"\resizebox{\ifdim\width>\linewidth\linewidth\else\width\fi}{!}{%"
    share = summary.get("saturated_share", 0.05)
    L = [r"% ehss sweep " + summary["name"] + r" -- needs \usepackage{booktabs} and \usepackage{graphicx}",
         r"\begin{table}[t]", r"\centering",
         r"\caption{Sweep " + _tex(summary["name"]) + f" on {_tex(summary['scenario'])}, {summary['n_samples']} paired "
         r"draws per grid point: " + _tex(label(m)) + f" [{_tex(unit)}], median"
         + (f" [q{lo:g}, q{hi:g}]" if qs else "") + r", worst (\textit{diverged} where a rollout diverged), "
         r"success [\%] with its Wilson 95\,\% interval, median saturation [\%] ($^\dagger$: above "
         + f"{100 * share:g}" + r"\,\%)." + (" " + _tex(summary["loop"].replace("`", "")) if summary.get("loop") else "")
         + "}",
         r"\label{tab:" + name + "-summary}", fit,
         r"\begin{tabular}{" + "l" * (len(keys) + 1) + "rrrr}", r"\toprule",
         " & ".join([*(_tex(k) for k in keys), "Law", "Median", "Worst", "Success", "Saturation"]) + r" \\",
         r"\midrule"]
    for g in summary["groups"]:
        st = g["metrics"].get(m) or {}
        med = _num(st.get("median"), scale) + (f" [{_num(st.get(f'q{lo:g}'), scale)}, {_num(st.get(f'q{hi:g}'), scale)}]"
                                               if qs and st.get("median") is not None else "")
        ci = g.get("success_interval")
        succ = f"{100 * g['success_probability']:.0f}" + (f" [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]" if ci else "")
        sat = (g["metrics"].get("saturation_fraction") or {}).get("median")
        satc = "--" if sat is None else f"{100 * sat:.2g}" + (r"$^\dagger$" if g.get("saturated") else "")
        pt = [_tex(g["point"][k]) if isinstance(g["point"][k], str) else f"{g['point'][k]:g}" for k in keys]
        L.append(" & ".join([*pt, _tex(g["controller"]), med, _num(st.get("worst"), scale), succ, satc]) + r" \\")
    L += [r"\bottomrule", r"\end{tabular}}", r"\end{table}"]
    return "\n".join(L) + "\n"
