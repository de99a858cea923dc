"""A tuning run's files: ``tune.json``, ``history.parquet``, ``heldout.parquet``,
``gains.toml``, ``tune.md`` and ``plots/``, each written atomically."""

from __future__ import annotations

import json
import os

import numpy as np

from .._io import atomic_write_text, dumps, toml_value
from ..plotting import save_figure
from ..runspec import write_table
from .config import TEST, TuneConfig, objective_unit

LABELS = ("initial", "tuned", "last", "baseline")


def history_table(cfg: TuneConfig, history: list):
    import pyarrow as pa

    cols = {}
    for row in history:
        for k, v in row.items():
            if k == "grad":
                for i, key in enumerate(cfg.keys):
                    cols.setdefault(f"grad:{key}", []).append(v[i])
            else:
                cols.setdefault(k, [])
    for k in cols:
        if not k.startswith("grad:"):
            cols[k] = [row.get(k) for row in history]
    for i, t in enumerate(cfg.objective):
        if f"term_{i}" in cols:
            cols[f"term:{t.label}"] = cols.pop(f"term_{i}")
    for k, c in enumerate(cfg.constraints):
        i = len(cfg.objective) + k
        if f"term_{i}" in cols:
            cols[f"constraint:{c.label}"] = cols.pop(f"term_{i}")
    return pa.table(cols)


def heldout_table(cfg: TuneConfig, tuner, m, n_rows: int):
    """Per held-out draw: the sampled values, then every metric per gain set."""
    import jax
    import pyarrow as pa

    from ..metrics import to_columns

    d = tuner.problem.batch(TEST)[2]
    data = {"sample_id": pa.array(np.arange(cfg.n_test), pa.int64())}
    for k, v in d.items():
        data[k] = pa.array(np.asarray(v).tolist())
    for i in range(n_rows):
        one = jax.tree.map(lambda a: a[i], m)
        for name, v in to_columns(one, cfg.n_test).items():
            data[f"{LABELS[i]}:{name}"] = pa.array(v)
    return pa.table(data)


def gains_toml(cfg: TuneConfig, result: dict, baseline: bool = False) -> str:
    """``gains.toml`` (the tuner's gains), or with ``baseline`` the gradient-free
    baseline's best training candidate, for ``--set-file``."""
    o, b = result["objective"], result["baseline"]
    what = (f"{b['method']} baseline, held-out objective {o['test_initial']:.6g} -> {b['test_final']:.6g}"
            if baseline else f"held-out objective {o['test_initial']:.6g} -> {o['test_final']:.6g}")
    values = b["params"] if baseline else {key: p["final"] for key, p in result["params"].items()}
    return gains_text(cfg, b["method"] if baseline else result["method"], values, what)


def gains_text(cfg: TuneConfig, method: str, values: dict, what: str) -> str:
    """A ``--set-file`` of tuned ``values`` with a comment line saying ``what`` they reached."""
    lines = [f"# ehss tune {cfg.name}: {cfg.controller} on {cfg.scenario}, {what}",
             "[tuned]", f"controller = {json.dumps(cfg.controller)}", f"scenario = {json.dumps(cfg.scenario)}",
             f"method = {json.dumps(method)}", f"fingerprint = {json.dumps(cfg.fingerprint())}", "", "[set]"]
    for key, v in values.items():
        lines.append(f"{json.dumps(key)} = {toml_value(v)}")
    return "\n".join(lines) + "\n"


def auto_line(a: dict) -> str:
    """What the race (``method = "auto"``) did: each member's spend, where it stopped, and who
    found the final gains."""
    rows = []
    for r in a["members"]:
        where = ("ran to the end" if r["stopped_at_rung"] is None else f"stopped after rung {r['stopped_at_rung'] + 1}")
        rows.append(f"{r['member']} {r['fpe']:.0f} fpe ({where}, best training objective {_fmt(r['best_train'])})")
    rungs = ", ".join(f"{x:g}" for x in a["rungs"])
    return (f"A race of {len(a['members'])} methods by successive halving (each member's share of the budget at the "
            f"end of the rungs: {rungs}): " + "; ".join(rows) + f". The final gains are {a['final_from']}'s")


def _fmt(v, digits=4):
    if v is None:
        return "-"
    if isinstance(v, (int, np.integer)):
        return str(v)
    return f"{v:.{digits}g}"


def to_markdown(cfg: TuneConfig, result: dict) -> str:
    o, b, gc = result["objective"], result["baseline"], result["gradient_check"]
    terms = " + ".join(result["objective"]["terms"])
    cost = result["cost"]
    mc = cost[result["method"]]
    gens = f"{result['steps']} generation{'s' * (result['steps'] != 1)}"
    how = (auto_line(result["auto"]) if result["method"] == "auto" else
           f"{gens} of guided ES ({2 * cfg.zo_pairs} candidates each, sigma {cfg.sigma:g})"
           if result["method"] == "guided_es" else
           f"{gens} of {result['method']} on the law as deployed"
           if result["method"] in ("cmaes", "random") else
           f"{result['steps']} line-searched {cfg.optimizer} steps ({result['method']}), learning rate "
           f"{cfg.learning_rate:g} of the normalised box, {result['gradient_mode']}-mode gradients")
    L = [f"# Tuning `{cfg.name}`: {cfg.controller} on {cfg.scenario}", "",
         f"Objective (minimised): {terms} [{objective_unit(cfg.objective)}], every objective below in that "
         f"unit. Training draws: {cfg.n_train}, held-out draws: {cfg.n_test} "
         f"(another stream of seed {cfg.seed}). {how}; {mc['fpe']:.0f} forward-pass equivalents "
         f"({result['rollouts']} deployed rollouts, {result['grad_rollouts']} gradient rollouts at "
         f"{mc['fpe_per_grad_rollout']:g} each), {result['wall_s']:.1f} s." + _wall_line(result), "",
         cfg.loop_line(), ""]
    if cfg.phi_train:
        pt = ", ".join(f"`{k}` {s:g} -> {e:g}" for k, (s, e) in cfg.phi_train.items())
        dep = ", ".join(f"`{k}` = {v:g}" for k, v in result["phi_deployed"].items())
        L += [f"Trained on boundary layers {pt}; every number below is the law as deployed ({dep}; 0 is the "
              "pure sign).", ""]
    L += ["## Gains", "", "| key | initial | tuned | baseline | bounds | scale |", "|---|---|---|---|---|---|"]
    for key, p in result["params"].items():
        bp = (b["params"] or {}).get(key)
        L.append(f"| `{key}` | {_fmt(p['initial'])} | {_fmt(p['final'])} | {_fmt(bp)} | "
                 f"[{p['low']:g}, {p['high']:g}] | {p['scale']} |")
    li = result["last_iterate"]
    sn = result["gradient_snr"]
    L += ["", (f"Tuned: the gains after step {result['selected_step']}, the best deployed training objective over "
                "every accepted point; the last iterate is its own column." if result["selected_step"] is not None
                else "Tuned: the best evaluated candidate on the training draws, the law as deployed."), "",
          "## Objective", "", "| | initial | tuned | last iterate | baseline |", "|---|---|---|---|---|",
          f"| training draws, deployed law | {_fmt(o['train_initial'])} | {_fmt(o['train_final'])} | "
          f"{_fmt(li['train'])} | {_fmt(b['train_final'])} |",
          f"| held-out draws, deployed law | {_fmt(o['test_initial'])} | {_fmt(o['test_final'])} | "
          f"{_fmt(li['test'])} | {_fmt(b['test_final'])} |", ""]
    if cfg.phi_train:
        L += [f"Training surrogate at the last step (phi_train): {_fmt(o['train_surrogate_final'])}.", ""]
    v = result["verdict"]
    pw = v["paired_win"]
    if v["no_better_gains"]:
        L += ["**No better gains were found**: no checkpoint improved the deployed training objective, so the "
              "tuned gains are the initial ones.", ""]
    else:
        word = ("better than" if pw["low"] > 0.5 else "worse than" if pw["high"] < 0.5 else
                "**no different** from")
        L += [f"Tuned against initial, paired on the held-out draws: the tuned gains are {word} the initial ones, "
              f"beating them on {100 * pw['fraction']:.1f} % of the draws (95 % bootstrap interval "
              f"{100 * pw['low']:.1f}-{100 * pw['high']:.1f} %; paired on the per-draw weighted metric sum; a "
              "diverged rollout loses its pair, a tie counts one half; no different: the interval holds 50 %).", ""]
    cols = [c for c in ("initial", "tuned", "baseline") if c in v["terms"][0]]
    L += ["Held-out objective per term (deployed law):", "", "| term | " + " | ".join(cols) + " |",
          "|---|" + "---|" * len(cols)]
    L += [f"| {t['term']} | " + " | ".join(_fmt(t[c]) for c in cols) + " |" for t in v["terms"]]
    L += [""] + _saturation_lines(result)
    if result.get("constraints"):
        L += [f"Constraints (exact penalty, rho = {cfg.penalty:g}: the objectives above are penalised where a "
              "constraint is violated), held-out draws:", "",
              "| constraint | limit | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
        L += [f"| {c['constraint']} | {c['max']:g} | " + " | ".join(
            f"{_fmt(c[k])} ({'met' if c[k + '_met'] else '**not met**'})" for k in cols) + " |"
            for c in result["constraints"]]
        L += [""]
    if b["train_final"] is not None:
        vb = v.get("baseline_vs_tuned")
        stat = ("" if not vb else
                f"; P(baseline beats tuner) = {vb['fraction']:.2f} [{vb['low']:.2f}, {vb['high']:.2f}] per held-out "
                f"draw (95 % bootstrap), " + ("**no difference**" if vb["verdict"] == "no difference" else
                                             f"the baseline is {vb['verdict']}"))
        L += [f"Baseline against tuner: training draws {_fmt(b['train_final'])} against {_fmt(o['train_final'])}, "
              f"held out {_fmt(b['test_final'])} against {_fmt(o['test_final'])}{stat}"
              + (" (**the baseline overfit**: better on the training draws, worse held out beyond the interval)."
                 if v["baseline_overfit"] else "."), ""]
    L += [
          f"Baseline: {b['method']}" + (f", population {b['population']} x {b['generations']} generations, "
                                        f"{b['rollouts']} rollouts" if b['method'] != "none" else "") + ".", "",
          f"Gradient check (central differences, step {gc['fd_step']:g} of the box): relative error "
          f"{_fmt(gc['rel_error_first'], 2)} at the first step, {_fmt(gc['rel_error_last'], 2)} at the last.",
          f"Training rollouts left out over all steps: {result['masked_rollouts']} diverged, "
          f"{result['gradient_dropped_rollouts']} more from the gradient only (a tangent that was not finite or "
          f"over {cfg.grad_outlier:g} x the median rollout's); steps skipped for want of a finite gradient: "
          f"{result['skipped_steps']}.", "",
          f"Gradient signal-to-noise ratio across the training draws (|mean| / standard error of the "
          f"per-draw contributions; above 1: the draws agree on its direction): median "
          f"{_fmt(sn['median'], 2)}, lowest {_fmt(sn['min'], 2)}, below 1 on {sn['steps_below_1']} of "
          f"{sn['steps_with_value']} steps.", "",
          *_cost_lines(cfg, result), *_chaos_lines(result),
          *(["## Warnings", "", *[f"- {w}" for w in result["warnings"]], ""] if result["warnings"] else []),
          "## Held-out metrics (median / p95 over non-diverged rollouts)", "",
          "| metric | unit | initial | tuned |", "|---|---|---|---|"]
    ti, tf = result["test_metrics"]["initial"], result["test_metrics"]["final"]
    from ..metrics import display, label

    for name in ti:
        if name == "diverged":
            L.append(f"| diverged | rollouts | {ti[name]} | {tf[name]} |")
            continue
        k, unit = display(name)
        sc = lambda v: None if v is None else v * k  # noqa: E731
        L.append(f"| {label(name)} | {unit} | {_fmt(sc(ti[name]['median']))} / {_fmt(sc(ti[name]['p95']))} | "
                 f"{_fmt(sc(tf[name]['median']))} / {_fmt(sc(tf[name]['p95']))} |")
    return "\n".join(L) + "\n"


def _total_fpe(cost: dict) -> float:
    return float(sum(c["fpe"] for c in cost.values() if isinstance(c, dict) and "fpe" in c))


def _wall_line(result: dict) -> str:
    """The run's wall time from start to end, compiles included, and its split."""
    tot, sp = result.get("wall_total_s"), result.get("wall_split_s")
    if tot is None or not sp:
        return ""
    return (f" This run took {tot:.1f} s from start to end, compiles included: "
            + ", ".join(f"{k.replace('_', ' ')} {v:.1f} s" for k, v in sp.items()) + ".")


def _saturation_lines(result: dict) -> list:
    """The valve's saturation at the initial and tuned gains, held out (flagged above
    :data:`ehss_jax.checks.SATURATED_SHARE`)."""
    from ..checks import SATURATED_SHARE

    tm = result.get("test_metrics") or {}
    val = {k: ((tm.get(k) or {}).get("saturation_fraction") or {}).get("median") for k in ("initial", "final")}
    if all(v is None for v in val.values()):
        return []
    txt = lambda v: "-" if v is None else f"{100 * v:.2g} %" + (" (**saturated**)" if v > SATURATED_SHARE else "")  # noqa: E731
    return [f"Valve saturation, the median share of sample periods with the commanded current past u_max over the "
            f"held-out draws: initial {txt(val['initial'])}, tuned {txt(val['final'])} (saturated: above "
            f"{100 * SATURATED_SHARE:g} %).", ""]


def _cost_lines(cfg: TuneConfig, result: dict) -> list:
    """The cost table: every method's evaluations in forward-pass equivalents (fpe)."""
    cost = result["cost"]
    meas = cost["measured"]
    how = ("pinned by the config" if meas.get("pinned") else
           "no gradient in this run, nothing to measure" if "ratio" not in meas and not cfg.uses_gradient else
           "measured by the interrupted run this one resumed" if "ratio" not in meas else
           f"measured in this run: gradient call {meas['gradient_s']:.3g} s against forward call "
           f"{meas['forward_s']:.3g} s, ratio {meas['ratio']:.3g}, rounded up to a quarter")
    L = ["## Cost", "", f"One deployed rollout is 1 fpe; one gradient rollout {result['cost'][result['method']]['fpe_per_grad_rollout']:g} "
         f"fpe ({how}). " + (f"Budget: {cost['budget_fpe']} fpe for every method" if cost["budget_fpe"] else
                             "The baseline gets what the tuner spent")
         + f"; spent in total, every method together: {_total_fpe(cost):.0f} fpe.", "",
         "| method | fpe | deployed rollouts | gradient rollouts | wall [s] |", "|---|---|---|---|---|"]
    for name, c in cost.items():
        if isinstance(c, dict) and "fpe" in c:
            L.append(f"| {name} | {c['fpe']:.0f} | {c['rollouts']} | {c['grad_rollouts']} | {c['wall_s']:.1f} |")
    gc = result["gradient_check"]
    L += ["", f"Not in the budget: the gradient checks ({gc['rollouts']} rollouts)"
          + (f", the cost measurement ({meas['rollouts']} + {meas['grad_rollouts']} gradient rollouts)"
             if "rollouts" in meas else "")
          + (f", the chaos measurement ({result['chaos']['grad_rollouts']} gradient rollouts)" if result["chaos"] else "")
          + f". Line searches backtracked on {result['backtracked_steps']} steps; {result['skipped_steps']} did not move.",
          ""]
    return L


def _chaos_lines(result: dict) -> list:
    ch = result["chaos"]
    if not ch:
        return []
    L = ["## Chaos at the initial gains", "",
         "Per-draw gradient contribution |c_i| of the surrogate against the horizon (Metz et al. 2021: a chaotic "
         "loop's tangents grow exponentially with it).", "",
         "| horizon [s] | median |c_i| | largest | not finite |", "|---|---|---|---|"]
    L += [f"| {r['horizon_s']:g} | {_fmt(r['median'])} | {_fmt(r['max'])} | {r['not_finite']} |" for r in ch["horizons"]]
    rate = ch["growth_rate_per_s"]
    L += ["", f"Fitted growth rate of the median: {_fmt(rate, 3)} 1/s"
          + (f", {ch['e_folds_over_horizon']:.3g} e-folds over the {ch['horizon_s']:g} s horizon" if rate is not None else "")
          + (". **The horizon exceeds what the gradient can see**" if ch["horizon_exceeds_gradient"] else "")
          + ".", ""]
    return L


def log_panel(ax, series: list, empty: str) -> None:
    """A log y axis over the finite positive values of ``series`` (``(x, y)`` lists), with plain
    labels at 1-2-5: a flat series gets a decade around it instead of one repeated label, and
    a panel with nothing to show says why."""
    import matplotlib.ticker as mticker

    ys = [y for xs_ys in series for _, y in xs_ys if y is not None and 0 < y < 1e300]
    if not ys:
        ax.text(0.5, 0.5, empty, transform=ax.transAxes, ha="center", va="center", fontsize=9, wrap=True)
        ax.set_yticks([])
        return
    ax.set_yscale("log")
    lo, hi = min(ys), max(ys)
    if hi < 3 * lo:
        mid = np.sqrt(lo * hi)
        lo, hi = mid / 3, mid * 3
    ax.set_ylim(lo / 1.3, hi * 1.3)
    ax.yaxis.set_major_locator(mticker.LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(mticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(mticker.NullFormatter())


def _finite(pts: list) -> list:
    return [(x, y) for x, y in pts if y is not None and np.isfinite(y) and abs(y) < 1e300]


def plots(cfg: TuneConfig, out: str, result: dict, history: list, curve: list, fmt: str = "png") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(16, 4.4), constrained_layout=True)
    sur = _finite([(r["step"] + 1, r["objective"]) for r in history])
    dep = _finite([(r["step"] + 1, r["train_deployed_after"]) for r in history if "train_deployed_after" in r])
    if sur:
        a1.plot(*zip(*sur), "-", label="surrogate (phi_train), training draws" if cfg.phi_train else "training draws")
    if dep:
        a1.plot(*zip(*dep), "o", label="deployed law, training draws")
    log_panel(a1, [sur, dep], "no steps: a population method" if not history else
               "no finite objective: every training rollout diverged")
    a1.set_xlabel("step")
    a1.set_ylabel("objective")
    a1.set_title(f"{result['method']} tuner")
    if sur or dep:
        a1.legend(fontsize=8)
    J0 = result["objective"]["train_initial"]
    grad = _finite([(c["fpe"], c["best_train"]) for c in result["curve"]])
    base = _finite([(0, J0)] + [(c["fpe"], c["best_train"]) for c in curve]) if curve else []
    if grad:
        a2.plot(*zip(*grad), ".-", label=f"{result['method']} (best so far)")
    if base:
        a2.plot(*zip(*base), "s-", ms=3, label=f"{result['baseline']['method']} (best so far)")
    log_panel(a2, [grad, base], "no finite objective on the deployed law")
    a2.set_xlabel("forward-pass equivalents spent")
    a2.set_ylabel("objective (deployed, training draws)")
    a2.set_title("objective reached per cost")
    if grad or base:
        a2.legend(fontsize=8)
    snr = _finite([(r["step"] + 1, r.get("grad_snr", np.nan)) for r in history])
    if snr:
        a3.plot(*zip(*snr), ".-")
        a3.axhline(1.0, color="grey", lw=0.8, ls="--", label="1: noise as large as the mean")
        a3.legend(fontsize=8)
    log_panel(a3, [snr, [(0, 1.0)] if snr else []],
               "no signal-to-noise ratio: fewer than two training rollouts gave a gradient on every step")
    a3.set_xlabel("gradient step")
    a3.set_ylabel("|mean| / standard error")
    a3.set_title("gradient agreement across training draws")
    fig.suptitle(f"{cfg.controller} on {cfg.scenario}")
    save_figure(fig, os.path.join(out, "plots", f"convergence.{fmt}"))
    plt.close(fig)

    steps = [r["step"] + 1 for r in history]
    P = len(cfg.params)
    cols = min(P, 2)
    rows = -(-P // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 3.4 * rows), squeeze=False)
    for ax in axes.ravel()[P:]:
        ax.set_visible(False)
    for ax, p in zip(axes.ravel(), cfg.params):
        ax.plot(steps, [r[f"param:{p.key}"] for r in history], "-")
        ax.axhline(p.low, color="grey", lw=0.8, ls="--")
        ax.axhline(p.high, color="grey", lw=0.8, ls="--")
        if p.scale == "log":
            ax.set_yscale("log")
        ax.set_xlabel("gradient step")
        ax.set_title(p.key)
    fig.suptitle("parameters per step (bounds dashed)")
    fig.tight_layout()
    save_figure(fig, os.path.join(out, "plots", f"params.{fmt}"))
    plt.close(fig)


def write_outputs(cfg: TuneConfig, out: str, result: dict, history: list, curve: list, tuner, m, us,
                  fmt: str = "png", stamp=None) -> None:
    """Every output of a tuning run; ``stamp(result)``, called before ``tune.md`` and
    ``tune.json`` are written, sets the wall time they report (the other files included)."""
    write_table(os.path.join(out, "history.parquet"), history_table(cfg, history))
    write_table(os.path.join(out, "heldout.parquet"), heldout_table(cfg, tuner, m, len(us)))
    atomic_write_text(os.path.join(out, "gains.toml"), gains_toml(cfg, result))
    if result["baseline"]["params"] is not None:
        atomic_write_text(os.path.join(out, "gains-baseline.toml"), gains_toml(cfg, result, baseline=True))
    plots(cfg, out, result, history, curve, fmt)
    if stamp is not None:
        stamp(result)
    atomic_write_text(os.path.join(out, "tune.md"), to_markdown(cfg, result))
    atomic_write_text(os.path.join(out, "tune.json"), dumps(result, indent=1))
