"""Bench outputs: ``bench.md``, ``bench.csv``, ``bench.tex`` (booktabs), ``bench.json``
and ``plots/``, each written atomically."""

from __future__ import annotations

import csv
import io
import os
import textwrap

import numpy as np

from .._io import atomic_write_text, dumps
from ..plotting import save_figure
from .stats import ERRORS, PAIR_METRIC, group, scores


def _mm(v):
    return "-" if v is None else f"{1e3 * v:.3g}"


def _g(v, d=3):
    return "-" if v is None else f"{v:.{d}g}"


def _pct(v):
    return "-" if v is None else f"{100 * v:.2g} %"


def _satmark(S: dict, c: str, e: str, mark: str = " sat.") -> str:
    return mark if S["per_condition"][c][e].get("saturated") else ""


def _success(s):
    return f"{100 * s['p']:.0f} % [{100 * s['low']:.0f}, {100 * s['high']:.0f}]"


def markdown(cfg, S: dict) -> str:
    conds, entries = S["conditions"], S["entries"]
    L = [f"# Bench `{cfg.name}`", "",
         f"{len(entries)} law / gain-set entries x {len(conds)} conditions x {cfg.n_samples} paired draws "
         f"(seed {cfg.seed}). Success: not diverged and max steady-state error <= {1e3 * cfg.tolerance:g} mm. "
         "Errors in mm, over the non-diverged rollouts; intervals are 95 %. "
         f"`sat.`: the entry's median share of sample periods with the valve saturated exceeds "
         f"{100 * cfg.saturated_share:g} % on that condition (a bang-bang result, whatever the law's equation).", "",
         ("## Headline: rank per condition by the tuners' objective (1 = the lowest "
          + " + ".join(S["rank_objective"]) + " over the non-diverged draws, after the fewest diverged ones)"
          if S.get("rank_by") == "objective" else
          "## Headline: rank per condition (1 = lowest median max_abs_error_ss, a diverged draw counted as "
          "infinite)"), "",
         "| entry | " + " | ".join(conds) + " | mean rank | worst condition (median, mm) |",
         "|---|" + "---|" * (len(conds) + 2)]
    for e in sorted(entries, key=lambda e: S["headline"][e]["mean_rank"]):
        h = S["headline"][e]
        L.append(f"| {e} | " + " | ".join(str(h["ranks"][c]) + _satmark(S, c, e) for c in conds)
                 + f" | {h['mean_rank']:.2f} | {h['worst_condition']} ({_mm(h['worst_median'])}) |")
    L += tuning_lines(S)
    L += margin_lines(cfg, S)
    L += front_lines(cfg, S)
    L += ["", f"## At a glance: median max steady-state error [mm] / success [%] ({1e3 * cfg.tolerance:g} mm "
          "tolerance)", "",
          "| condition | " + " | ".join(entries) + " |", "|---|" + "---|" * len(entries)]
    for c in conds:
        cells = []
        for e in entries:
            s = S["per_condition"][c][e]
            m = s["max_abs_error_ss"]["median"]
            cells.append(("-" if m is None else f"{1e3 * m:.2g}") + f" / {100 * s['success']['p']:.0f}"
                         + (f" ({s['diverged']} div.)" if s["diverged"] else "") + _satmark(S, c, e))
        L.append(f"| {c} | " + " | ".join(cells) + " |")
    L += ["", "## Per condition", ""]
    by_name = {cond.name: cond for cond in cfg.conditions}
    for c in conds:
        L += [f"### {c}", "", condition_line(by_name[c]), "",
              "| entry | max err median / IQM / p95 [mm] | rms err median / IQM / p95 [mm] | success | "
              "effort [A^2 s] | chattering_valve, horizon / steady state [A/s] | chattering (raw) [A/s] | "
              "saturation [% of periods] | diverged |",
              "|---|---|---|---|---|---|---|---|---|"]
        for e in entries:
            s = S["per_condition"][c][e]
            m, r = s["max_abs_error_ss"], s["rms_error"]
            L.append(f"| {e} | {_mm(m['median'])} / {_mm(m['iqm'])} / {_mm(m['p95'])} | "
                     f"{_mm(r['median'])} / {_mm(r['iqm'])} / {_mm(r['p95'])} | {_success(s['success'])} | "
                     f"{_g(s['control_effort'])} | {_g(s.get('chattering_valve'))} / {_g(s.get('chattering_valve_ss'))} | "
                     f"{_g(s['chattering'])} | {_pct(s.get('saturation_fraction'))}"
                     f"{' **saturated**' if s.get('saturated') else ''} | {s['diverged']} |")
        L.append("")
    L += ["## Paired comparisons", "",
          f"P(A beats B) on {PAIR_METRIC} over the same draws (a diverged rollout loses its pair, ties count 1/2), "
          "percentile-bootstrap 95 % interval, Wilcoxon signed-rank p-value. Shown: laws against each other on "
          "the same gain set, and each law's tuned gains against its thesis gains; `bench.csv` and `bench.json` "
          "hold every pair.", "",
          "| condition | A | B | P(A beats B) | 95 % interval | Wilcoxon p |", "|---|---|---|---|---|---|"]
    for p in S["pairs"]:
        (la, ga), (lb, gb) = p["a"].split("/"), p["b"].split("/")
        if ga == gb or la == lb:
            L.append(f"| {p['condition']} | {p['a']} | {p['b']} | {p['p_a_beats_b']:.2f} | "
                     f"[{p['low']:.2f}, {p['high']:.2f}] | {p['wilcoxon_p']:.2g} |")
    if S.get("best_pairs"):
        L += ["", "Law against law, each with its best gain set on the condition (the lowest median error, chosen "
              "on these same draws, so the comparison favours the law with more sets a little):", "",
              "| condition | A | B | P(A beats B) | 95 % interval | Wilcoxon p |", "|---|---|---|---|---|---|"]
        for p in S["best_pairs"]:
            L.append(f"| {p['condition']} | {p['a']} | {p['b']} | {p['p_a_beats_b']:.2f} | "
                     f"[{p['low']:.2f}, {p['high']:.2f}] | {p['wilcoxon_p']:.2g} |")
    if S.get("gains"):
        L += ["", "## Gain sets", "", "What each entry ran with on the first condition's scenario (`*`: an untuned "
              "default, no source gives it).", "", "| entry | gains |", "|---|---|"]
        L += [f"| {e} | {S['gains'][e]} |" for e in entries]
    if S.get("warnings"):
        L += ["", "## Warnings", "", *[f"- {w}" for w in S["warnings"]]]
    return "\n".join(L) + "\n"


def condition_line(cond) -> str:
    """A condition's scenario and the loop it runs on (:func:`ehss_jax.hardware.loop_line`)."""
    from ..hardware import beneath, loop_line

    own = {**beneath(cond.hardware, cond.scenario, cond.fixed.get("observer.kind"), cond.sample), **cond.fixed}
    fixed = {k: v for k, v in own.items() if k not in cond.sample}
    return f"Scenario `{cond.scenario}`. " + loop_line(cond.hardware, fixed, list(cond.sample), cond.scenario)


def tuning_lines(S: dict) -> list:
    """What ``--tune`` did: one method, budget and objective for every law."""
    T = S.get("tuning")
    if not T:
        return []
    how = "mean" if T["across"] == "mean" else f"CVaR of the worst {T['alpha']:g} of conditions"
    L = ["", "## Tuning inside the bench (--tune)", "",
         f"Every law tuned by {T['method']} with {T['budget_fpe']} forward-pass equivalents (one rollout on any "
         f"condition = 1; {len(T['laws'])} laws x {T['budget_fpe']} = {len(T['laws']) * T['budget_fpe']} fpe budgeted "
         f"in total, {sum(r['cost']['fpe'] for r in T['laws'].values()):.0f} spent), on {T['n_train']} training draws per condition (the `train/` stream of the bench's seed; "
         f"every other number in this file is on the bench's own draws), objective {' + '.join(T['objective'])} per condition, "
         f"combined over the conditions by their {how}. The tuned gains are the `tuned` set.", "",
         "| law | fpe spent | generations x population | training objective, thesis -> tuned | wall [s] | "
         "tuned gains |", "|---|---|---|---|---|---|"]
    for law, r in T["laws"].items():
        g = ", ".join(f"{k.split('.', 1)[1]} = {v:.4g}" for k, v in r["gains"].items())
        L.append(f"| {law} | {r['cost']['fpe']:.0f} | {r['generations']} x {r['population']} | "
                 f"{r['train_objective']['initial']:.4g} -> {r['train_objective']['tuned']:.4g} | "
                 f"{r['cost']['wall_s']:.0f} | {g} |")
    return L


def key_unit(key: str) -> str:
    from ..scenarios import META

    return (META.get(key) or ("",))[0]


def margin_cell(r: dict) -> str:
    """One entry's margin on one condition, in words."""
    u = key_unit(r["key"])
    u = "" if u in ("", "-") else f" {u}"
    lo, hi = r["search"]
    past = r.get("fails_past") or []
    again = f", fails again at {', '.join(f'{v:.4g}' for v in past)}{u}" if past else ""
    if r["value"] is not None:
        bound = "at least" if r["direction"] == "min" else "at most"
        return f"{bound} {r['value']:.4g}{u} [{r['low']:.4g}, {r['high']:.4g}]{again}"
    bad = lo if r["direction"] == "min" else hi
    if any(p["holds"] for p in r["curve"]):
        return f"holds already at {bad:g}{u}{again}"
    return f"holds nowhere in [{lo:g}, {hi:g}]{u}"


def margin_lines(cfg, S: dict) -> list:
    """A margins table per key: per entry and condition, the critical value with its bracket."""
    if not S.get("margins"):
        return []
    from .margin import records

    L = []
    for m, M in records(cfg, S["margins"]):
        conds = [c.name for c in m.on(cfg.conditions)]
        what = ("the smallest value of" if m.direction == "min" else "the largest value of")
        L += ["", f"## Margin on `{m.key}`", "",
              f"Per entry and condition: {what} `{m.key}` at which at least {100 * m.share:g} % of the condition's "
              f"{cfg.n_samples} draws hold the {1e3 * cfg.tolerance:g} mm tolerance (not diverged), searched over "
              f"[{m.low:g}, {m.high:g}] on a {'linear integer' if m.integer else 'log'} grid of {len(m.grid())} "
              f"values, then {m.bisections} bisections; the bracket is the search's last interval. The key overrides "
              "the condition's own value (its hardware profile's too). "
              f"`plots/{margin_plot_name(cfg, m, '<condition>')}` draws each law's best set's p95 error against "
              "the key.", "",
              "| entry | " + " | ".join(conds) + " |", "|---|" + "---|" * len(conds)]
        for e in S["entries"]:
            if e in M:
                L.append(f"| {e} | " + " | ".join(margin_cell(M[e][c]) if c in M[e] else "-" for c in conds) + " |")
    return L


def margin_plot_name(cfg, m, condition: str, fmt: str = "png") -> str:
    """``margin_<condition>.png``; with several margins, ``margin_<condition>_<key>.png``."""
    return f"margin_{condition}" + (f"_{m.key}" if cfg.margin_array else "") + f".{fmt}"


def margin_plots(cfg, S: dict, out: str, fmt: str) -> None:
    """Per margin and condition: the p95 error of each law's best set (the lowest median
    error on the condition) against the margin's key, the tolerance and each critical value."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    from .margin import records

    colors = {law: f"C{i}" for i, law in enumerate(cfg.controllers)}
    for m, M in records(cfg, S["margins"]):
        u = key_unit(m.key)
        for c in [c.name for c in m.on(cfg.conditions)]:
            fig, ax = plt.subplots(figsize=(8.5, 4.6), constrained_layout=True)
            for law in cfg.controllers:
                mine = [e for e in S["entries"] if e.split("/")[0] == law and e in M and c in M[e]]
                if not mine:
                    continue
                e = min(mine, key=lambda x: S["per_condition"][c][x]["median_all"])
                r = M[e][c]
                xs = [p["value"] for p in r["curve"]]
                ys = [1e3 * p["p95_error"] if np.isfinite(p["p95_error"]) else np.nan for p in r["curve"]]
                ax.plot(xs, ys, "o-", color=colors[law], label=f"{e}: {margin_cell(r)}")
                if r["value"] is not None:
                    ax.axvline(r["value"], color=colors[law], ls=":", lw=1)
            ax.axhline(1e3 * cfg.tolerance, color="k", ls="--", lw=0.8, label=f"tolerance {1e3 * cfg.tolerance:g} mm")
            if not m.integer:
                ax.set_xscale("log")
            ax.set_yscale("log")
            for axis in ([ax.xaxis] if not m.integer else []) + [ax.yaxis]:
                # 1-2-5 labels, none overlapping (matplotlib's minor labels collide on a short log axis).
                axis.set_major_locator(matplotlib.ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
                axis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
                axis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.set_xlabel(f"{m.key}" + (f" [{u}]" if u and u != "-" else "") + " (dotted: each critical value)")
            ax.set_ylabel("p95 of max |e| in the steady-state window [mm]")
            ax.set_title(f"{cfg.name}: {c}, margin on {m.key} ({cfg.n_samples} draws, {100 * m.share:g} % must hold)")
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
            save_figure(fig, os.path.join(out, "plots", margin_plot_name(cfg, m, c, fmt)))
            plt.close(fig)


def _lim(x) -> str:
    return "none" if not np.isfinite(x) else f"{x:g}"


def failing(p: dict) -> bool:
    """A best-per-budget pick that fails the tolerance on most of the condition's draws."""
    return not p.get("success", 1.0) > 0.5


def _best_cell(p: dict, bold: bool = True) -> str:
    """A best-per-budget pick: bold where it holds the tolerance on most draws without
    saturating the valve (a saturated pick is a bang-bang result, marked, never bold)."""
    name = f"{p['law']} ({p['gains']})" + (" sat." if p.get("saturated") else "")
    if failing(p):
        return f"{name}, **failing** ({100 * p.get('success', 0.0):.0f} % hold the tolerance)"
    return f"**{p['law']}** ({p['gains']})" if bold and not p.get("saturated") else name


def front_lines(cfg, S: dict) -> list:
    """The best-law-per-budget table and the fronts' figures."""
    if not S.get("best_per_budget"):
        return []
    fm = S["front_metric"]
    L = ["", f"## Best law per budget: {fm['label']} <= limit", "",
         f"For each limit on {fm['label']} (over the non-diverged draws of the condition, the reduction the fronts "
         "were tuned with) and each condition: the law whose gain sets (its front's points and every other set) meet "
         "the limit on that condition's draws with the lowest p95 of max_abs_error_ss (a diverged draw infinite), "
         "the runner-up law (its best set meeting the limit), and P(best beats runner-up) on the paired draws with "
         "its 95 % bootstrap interval. The sets are chosen on these same draws, which favours a law with more sets "
         "a little. A law in bold holds the tolerance on most draws without saturating the valve; one that does not "
         "hold it is marked **failing** (the least bad of what meets the limit, not a design to use), and `sat.` "
         "marks a saturated set (never bold: a bang-bang result).", "",
         "| limit | condition | best law (gains) | p95 error [mm] | its value | runner-up (gains) | p95 [mm] | "
         "P(beats runner-up) [95 %] |", "|---|---|---|---|---|---|---|---|"]
    for r in S["best_per_budget"]:
        b, u = r["best"], r["runner_up"]
        if b is None:
            L.append(f"| {_lim(r['limit'])} | {r['condition']} | none meets it | - | - | - | - | - |")
            continue
        cell = (f"{r['p_beats_runner_up']['p']:.2f} [{r['p_beats_runner_up']['low']:.2f}, "
                f"{r['p_beats_runner_up']['high']:.2f}]" if u else "-")
        L.append(f"| {_lim(r['limit'])} | {r['condition']} | {_best_cell(b)} | {_mm(b['p95_error'])} | "
                 f"{_g(b['value'])} | " + (f"{_best_cell(u, bold=False)} | {_mm(u['p95_error'])}" if u else "- | -")
                 + f" | {cell} |")
    L += ["", "Fronts per condition: `plots/fronts_<condition>.png` (p95 error against the constrained metric, one "
          "line per law's front, its other gain sets as open markers).", ""]
    return L


def csv_text(S: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["table", "condition", "entry", "other", "max_abs_error_ss_median", "max_abs_error_ss_iqm",
                "max_abs_error_ss_p95", "rms_error_median", "rms_error_iqm", "rms_error_p95", "success",
                "success_low", "success_high", "control_effort_median", "chattering_valve_median",
                "chattering_valve_ss_median", "chattering_raw_median",
                "saturation_fraction_median", "saturated", "diverged", "p_a_beats_b", "p_low", "p_high",
                "wilcoxon_p"])
    for c in S["conditions"]:
        for e in S["entries"]:
            s = S["per_condition"][c][e]
            w.writerow(["entry", c, e, "", *[s[m][k] for m in ERRORS for k in ("median", "iqm", "p95")],
                        s["success"]["p"], s["success"]["low"], s["success"]["high"], s["control_effort"],
                        s.get("chattering_valve"), s.get("chattering_valve_ss"), s["chattering"],
                        s["saturation_fraction"], int(bool(s.get("saturated"))), s["diverged"],
                        "", "", "", ""])
    for p in S["pairs"]:
        w.writerow(["pair", p["condition"], p["a"], p["b"], *[""] * 16, p["p_a_beats_b"], p["low"], p["high"],
                    p["wilcoxon_p"]])
    return buf.getvalue()


def _tex(s: str) -> str:
    return s.replace("_", r"\_").replace("%", r"\%")


def _texpct(v) -> str:
    return "-" if v is None else f"{100 * v:.2g}"


def _label(*parts) -> str:
    return "tab:" + "-".join("".join(ch if ch.isalnum() else "-" for ch in p) for p in parts)


def latex(cfg, S: dict) -> str:
    r"""Booktabs tables: the headline ranks, then one compact table per condition (max error
    median / p95 / worst [mm], success with its Wilson interval, effort, the chattering the
    valve sees), each with its ``\label``; a table wider than the text shrinks to it, a
    narrower one keeps its size."""
    conds, entries = S["conditions"], S["entries"]
    fit = r"\resizebox{\ifdim\width>\linewidth\linewidth\else\width\fi}{!}{%"
    L = [r"% ehss bench " + cfg.name + r" -- needs \usepackage{booktabs} and \usepackage{graphicx}",
         r"\begin{table}[t]", r"\centering",
         (r"\caption{Rank per condition (1: lowest " + _tex(" + ".join(S["rank_objective"]))
          + r" over the non-diverged draws, after the fewest diverged ones).}" if S.get("rank_by") == "objective" else
          r"\caption{Rank per condition (1: lowest median steady-state max error; diverged counts as infinite).}"),
         r"\label{" + _label(cfg.name, "ranks") + "}",
         fit, r"\begin{tabular}{l" + "c" * len(conds) + "cl}", r"\toprule",
         "Entry & " + " & ".join(_tex(c) for c in conds) + r" & Mean & Worst \\", r"\midrule"]
    for e in sorted(entries, key=lambda e: S["headline"][e]["mean_rank"]):
        h = S["headline"][e]
        L.append(_tex(e) + " & " + " & ".join(str(h["ranks"][c]) + _satmark(S, c, e, r"$^\dagger$") for c in conds)
                 + f" & {h['mean_rank']:.2f} & {_tex(h['worst_condition'])} \\\\")
    L += [r"\bottomrule", r"\end{tabular}}",
          r"\par\smallskip{\footnotesize $^\dagger$: the valve saturated in more than "
          + f"{100 * cfg.saturated_share:g}" + r"\,\% of sample periods (median over the draws).}", r"\end{table}"]
    for c in conds:
        chat = "chattering_valve" if all("chattering_valve" in S["per_condition"][c][e] for e in entries) \
            else "chattering"
        L += ["", r"\begin{table}[t]", r"\centering",
              r"\caption{Condition " + _tex(c) + r": steady-state max error [mm] (median, p95, worst; div.: a draw "
              r"diverged), success [\%] with its Wilson 95\,\% interval, median control effort [A$^2$\,s] and "
              r"median " + _tex(chat) + r" [A/s], median share of periods with the valve saturated [\%] "
              r"($^\dagger$: above " + f"{100 * cfg.saturated_share:g}" + r"\,\%).}",
              r"\label{" + _label(cfg.name, c) + "}",
              fit, r"\begin{tabular}{lrrrrrrr}", r"\toprule",
              r"Entry & Median & p95 & Worst & Success & Effort & Chattering & Saturation \\", r"\midrule"]
        for e in entries:
            s_ = S["per_condition"][c][e]
            m, su = s_["max_abs_error_ss"], s_["success"]
            worst = "div." if s_.get("worst") is None else _mm(s_["worst"])
            L.append(f"{_tex(e)} & {_mm(m['median'])} & {_mm(m['p95'])} & {worst} & "
                     f"{100 * su['p']:.0f} [{100 * su['low']:.0f}, {100 * su['high']:.0f}] & "
                     f"{_g(s_['control_effort'])} & {_g(s_[chat])} & {_texpct(s_.get('saturation_fraction'))}"
                     + (r"$^\dagger$" if s_.get("saturated") else "") + r" \\")
        L += [r"\bottomrule", r"\end{tabular}}", r"\end{table}"]
    return "\n".join(L) + "\n"


def plots(cfg, S: dict, table, out: str, fmt: str = "png") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = group(table)
    entries = [tuple(e.split("/")) for e in S["entries"]]
    labels = S["entries"]
    colors = {law: f"C{i}" for i, law in enumerate(cfg.controllers)}
    # The colour is the law, the style the gain set: thesis pale (boxes) or dashed (lines), and
    # each further set its own hatch and line style.
    sets = list(dict.fromkeys(["thesis"] + [gs for _, gs in entries if gs != "thesis"]))
    hatch = {gs: ["", "", "//", "..", "xx"][min(i, 4)] for i, gs in enumerate(sets)}
    line = {gs: ["--", "-", ":", "-.", (0, (6, 1.5, 1, 1.5, 1, 1.5))][min(i, 4)] for i, gs in enumerate(sets)}
    for c in S["conditions"]:
        fig, ax = plt.subplots(figsize=(1.1 * len(entries) + 2, 4))
        data, names = [], []
        for (law, gs), lab in zip(entries, labels):
            cols = g[(c, law, gs)]
            v = 1e3 * np.asarray(cols[PAIR_METRIC], float)[~np.asarray(cols["diverged"], bool)]  # mm
            data.append(np.maximum(v, 1e-6))
            nd = S["per_condition"][c][lab]["diverged"]
            names.append(lab + (f"\n({nd} diverged)" if nd else ""))
        bp = ax.boxplot(data, patch_artist=True, showfliers=True, medianprops={"color": "k"})
        for patch, (law, gs) in zip(bp["boxes"], entries):
            patch.set_facecolor(matplotlib.colors.to_rgba(colors[law], 0.35 if gs == "thesis" else 0.8))
            patch.set_hatch(hatch[gs])
        ax.set_xticks(range(1, len(names) + 1), names, rotation=30, ha="right", fontsize=8)
        ax.set_yscale("log")
        ax.axhline(1e3 * cfg.tolerance, color="k", ls="--", lw=0.8, label=f"tolerance {1e3 * cfg.tolerance:g} mm")
        handles = ax.get_legend_handles_labels()[0] + [
            matplotlib.patches.Patch(facecolor=(0.5, 0.5, 0.5, 0.35 if gs == "thesis" else 0.8), hatch=hatch[gs],
                                     label=f"{gs} gains") for gs in sets]
        ax.set_ylabel("max |e| in the steady-state window [mm]")
        ax.set_title(f"{cfg.name}: {c} ({cfg.n_samples} paired draws)")
        ax.legend(handles=handles, fontsize=8, loc="upper left", bbox_to_anchor=(1.005, 1.0))
        save_figure(fig, os.path.join(out, "plots", f"box_{c}.{fmt}"))
        plt.close(fig)

    if S.get("front_points"):
        front_plots(cfg, S, out, fmt)
    if S.get("margins"):
        margin_plots(cfg, S, out, fmt)

    # Win probability: averaged over the conditions, and one matrix per condition; an entry
    # that saturates the valve is marked on its axis (a win of a bang-bang law is no finding).
    W = win_matrix(S, labels)
    share = f"sat.: the valve saturated in more than {100 * cfg.saturated_share:g} % of periods (median draw)"
    _win_plot(plt, W, win_labels(S, labels), "P(A beats B), mean over conditions",
              f"{cfg.name}: win probability on {PAIR_METRIC}", os.path.join(out, "plots", f"win_matrix.{fmt}"),
              share + ", on k of N conditions")
    for c in S["conditions"]:
        _win_plot(plt, win_matrix(S, labels, c), win_labels(S, labels, c), "P(A beats B) on this condition's draws",
                  f"{cfg.name}: {c}, win probability on {PAIR_METRIC}",
                  os.path.join(out, "plots", f"win_matrix_{c}.{fmt}"), share)

    # Performance profile over every (condition, draw).
    E = np.stack([np.concatenate([scores(g[(c, law, gs)]) for c in S["conditions"]]) for law, gs in entries])
    best = np.min(E, axis=0)
    ratio = np.where(np.isfinite(E) & (best[None] > 0), E / np.where(best > 0, best, 1.0)[None], np.inf)
    ratio = np.where(np.isfinite(E) & (best[None] == 0), np.where(E == 0, 1.0, np.inf), ratio)
    taus = np.logspace(0, 3, 200)
    fig, ax = plt.subplots(figsize=(8.5, 4.5))
    # A saturating entry's curve is a bang-bang result's: its legend says so, as the win matrix's axes do.
    marked = win_labels(S, labels)
    for k, ((law, gs), lab) in enumerate(zip(entries, marked)):
        ax.plot(taus, [(ratio[k] <= t).mean() for t in taus], color=colors[law], ls=line[gs], label=lab)
    ax.set_xscale("log")
    ax.set_xlabel("tau: factor of the best entry's max |e| on the same draw")
    ax.set_ylabel("share of (condition, draw) within tau of the best")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"{cfg.name}: performance profile ({len(S['conditions'])} conditions x {cfg.n_samples} draws)")
    saturating = any("(sat." in lab for lab in marked)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), title_fontsize=7,
              title=textwrap.fill(share + ", on k of N conditions", 48) if saturating else None)
    save_figure(fig, os.path.join(out, "plots", f"profile.{fmt}"))
    plt.close(fig)


def win_matrix(S: dict, labels: list, condition: str | None = None) -> np.ndarray:
    """``W[i, j] = P(entry i beats entry j)`` from the bench's pairs: on one condition, or
    averaged over the conditions (``condition`` None); NaN on the diagonal."""
    n = len(labels)
    W = np.full((n, n), np.nan)
    acc = {}
    for p in S["pairs"]:
        if condition is None or p["condition"] == condition:
            acc.setdefault((p["a"], p["b"]), []).append(p["p_a_beats_b"])
    idx = {e: i for i, e in enumerate(labels)}
    for (a, b), v in acc.items():
        W[idx[a], idx[b]] = np.mean(v)
        W[idx[b], idx[a]] = 1 - np.mean(v)
    return W


def win_labels(S: dict, labels: list, condition: str | None = None) -> list:
    """The win matrix's axis labels: an entry saturated on ``condition`` marked "sat.", or,
    over every condition (``None``), "sat. k/N" where it is saturated on k of the N."""
    conds = S["conditions"] if condition is None else [condition]
    out = []
    for e in labels:
        k = sum(bool(S["per_condition"][c][e].get("saturated")) for c in conds)
        out.append(e if not k else f"{e} (sat.)" if condition is not None else f"{e} (sat. {k}/{len(conds)})")
    return out


def _win_plot(plt, W, labels, bar: str, title: str, path: str, note: str = "") -> None:
    n = len(labels)
    fig, ax = plt.subplots(figsize=(0.8 * n + 3, 0.7 * n + 2))
    im = ax.imshow(W, cmap="RdBu", vmin=0, vmax=1)
    for i in range(n):
        for j in range(n):
            if i != j and np.isfinite(W[i, j]):
                ax.text(j, i, f"{W[i, j]:.2f}", ha="center", va="center", fontsize=7,
                        color="w" if abs(W[i, j] - 0.5) > 0.3 else "k")
    ax.set_xticks(range(n), labels, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(n), labels, fontsize=8)
    # The note goes under the axis's name, below the tick labels, never over them.
    ax.set_xlabel("B" + (f"\n{note}" if note and any("(sat." in lab for lab in labels) else ""), fontsize=8)
    ax.set_ylabel("A")
    fig.colorbar(im, ax=ax, label=bar)
    ax.set_title(title)
    save_figure(fig, path)
    plt.close(fig)


def write_outputs(cfg, S: dict, table, out: str, fmt: str = "png") -> None:
    atomic_write_text(os.path.join(out, "bench.md"), markdown(cfg, S))
    atomic_write_text(os.path.join(out, "bench.csv"), csv_text(S))
    atomic_write_text(os.path.join(out, "bench.tex"), latex(cfg, S))
    plots(cfg, S, table, out, fmt)
    atomic_write_text(os.path.join(out, "bench.json"), dumps(S, indent=1))


def front_plots(cfg, S: dict, out: str, fmt: str) -> None:
    """``plots/fronts_<condition>.png``: each law's front on the condition's draws."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fm = S["front_metric"]
    colors = {law: f"C{i}" for i, law in enumerate(cfg.controllers)}
    for c, pts in S["front_points"].items():
        fig, ax = plt.subplots(figsize=(9.5, 5.2), constrained_layout=True)
        ys = []
        for law in cfg.controllers:
            mine = [p for p in pts.values() if p["law"] == law]
            fr = sorted([p for p in mine if p["front"]], key=lambda p: p["limit"])
            fr = [p for p in fr if np.isfinite(p["value"]) and np.isfinite(p["p95_error"]) and p["value"] > 0]
            if fr:
                ax.plot([p["value"] for p in fr], [1e3 * p["p95_error"] for p in fr], "o-", color=colors[law],
                        label=f"{law} front, each point labelled with its limit")
                for xy, names in point_labels(fr).items():
                    # Points that landed on the same gains share one label; the laws' labels
                    # sit above and below their points by turns, so that coinciding fronts stay legible.
                    k = cfg.controllers.index(law)
                    ax.annotate(names, xy, textcoords="offset points", xytext=(4, 3 if k % 2 == 0 else -9),
                                fontsize=6, color=colors[law])
                ys += [1e3 * p["p95_error"] for p in fr]
            other = [p for p in mine if not p["front"] and np.isfinite(p["value"]) and np.isfinite(p["p95_error"])
                     and p["value"] > 0]
            if other:
                ax.plot([p["value"] for p in other], [1e3 * p["p95_error"] for p in other], "o", mfc="none",
                        color=colors[law], label=f"{law}, its other gain sets")
                ys += [1e3 * p["p95_error"] for p in other]
        ax.axhline(1e3 * cfg.tolerance, color="k", ls="--", lw=0.8, label=f"tolerance {1e3 * cfg.tolerance:g} mm")
        for lim in S["front_limits"]:
            if np.isfinite(lim):
                ax.axvline(lim, color="0.88", lw=0.6, zorder=0)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"{fm['label']} on this condition's draws [{_unit(fm['metric'])}] (grey: the fronts' limits)")
        ax.set_ylabel("p95 of max |e| in the steady-state window [mm]")
        ax.set_title(f"{cfg.name}: {c} ({cfg.n_samples} paired draws)")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        save_figure(fig, os.path.join(out, "plots", f"fronts_{c}.{fmt}"))
        plt.close(fig)


def point_labels(fr: list) -> dict:
    """``{(value, p95 error [mm]): label}`` of a front's points on one condition: the points at
    one place (the same gains, or results equal to 1e-9) share one label, "<= 0.1, 0.3" or
    "<= 30, unconstrained", in the order of their limits."""
    out: dict = {}
    for p in sorted(fr, key=lambda p: p["limit"]):
        xy = (p["value"], 1e3 * p["p95_error"])
        key = next((k for k in out if np.allclose(k, xy, rtol=1e-9, atol=0)), xy)
        out.setdefault(key, []).append(_lim(p["limit"]) if np.isfinite(p["limit"]) else "unconstrained")
    return {k: ("<= " + ", ".join(v)) if v[0] != "unconstrained" else "unconstrained" for k, v in out.items()}


def _unit(metric: str) -> str:
    from ..metrics import UNITS

    return UNITS.get(metric, "-")
