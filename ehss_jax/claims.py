"""Measure the thesis's Chapter 4 claims (MODEL.md section 8) and report them.

``ehss claims [--out FILE.md] [--json]`` runs every Chapter 4 scenario at its
registered settings (``Ts = 1e-5``) and prints a table: scenario, metric,
value, what the thesis says, and whether the claim holds. The criteria are
fixed here before the numbers are seen; nothing is tuned to agree.
"""

from __future__ import annotations

import dataclasses

from .closed_loop import simulate
from .scenarios import REGISTRY, build

CHAPTER4 = [n for n in REGISTRY if n.startswith("fig4.")]


@dataclasses.dataclass
class Claim:
    scenario: str
    metric: str
    value: str
    thesis: str
    holds: bool
    criterion: str


def run_all(names=CHAPTER4, overrides=None) -> dict[str, dict]:
    out = {}
    for name in names:
        m = simulate(build(name, overrides or {}))
        out[name] = {k: float(v) for k, v in m.as_dict().items()}
    return out


def evaluate(r: dict[str, dict]) -> list[Claim]:
    c: list[Claim] = []
    mm = lambda v: f"{v * 1e3:.3g} mm"  # noqa: E731
    for name in ("fig4.2", "fig4.3", "fig4.4", "fig4.5"):
        v = r[name]["max_abs_error_ss"]
        c.append(Claim(name, "max_abs_error_ss", mm(v),
                       "constant-gain law: steady-state error in the millimetre range",
                       1e-4 <= v < 1e-2, "0.1 mm <= max |e| (last 30 %) < 10 mm"))
    v = r["fig4.2"]["saturation_fraction"]
    c.append(Claim("fig4.2", "saturation_fraction / chattering",
                   f"{v:.3f} / {r['fig4.2']['chattering']:.3g} A/s",
                   "constant-gain law: oscillating control input in the transient",
                   r["fig4.2"]["chattering"] > 2 * r["fig4.6"]["chattering"],
                   "chattering > 2x that of the time-varying law (fig4.6)"))
    for const, tv in (("fig4.2", "fig4.6"), ("fig4.4", "fig4.8"), ("fig4.5", "fig4.9")):
        a, b = r[const], r[tv]
        c.append(Claim(f"{tv} vs {const}", "chattering",
                       f"{b['chattering']:.3g} vs {a['chattering']:.3g} A/s",
                       "time-varying gain gives a smoother control", b["chattering"] < a["chattering"],
                       "chattering(time-varying) < chattering(constant)"))
        c.append(Claim(f"{tv} vs {const}", "rms_error",
                       f"{mm(b['rms_error'])} vs {mm(a['rms_error'])}",
                       "time-varying gain gives a smaller error", b["rms_error"] < a["rms_error"],
                       "rms (last 30 %, time-varying) < rms (constant)"))
    for fig in ("4.16", "4.15"):
        smc, tv = r[f"fig{fig}-smc"], r[f"fig{fig}-tv"]
        ref = "0.3 m" if fig == "4.16" else "0.2 m"
        c.append(Claim(f"fig{fig}-smc vs -tv", "max_abs_error_ss",
                       f"{mm(smc['max_abs_error_ss'])} vs {mm(tv['max_abs_error_ss'])}",
                       f"classical SMC keeps a larger steady-state error at {ref}",
                       smc["max_abs_error_ss"] > tv["max_abs_error_ss"], "SMC error > time-varying error"))
        c.append(Claim(f"fig{fig}-smc vs -tv", "chattering",
                       f"{smc['chattering']:.3g} vs {tv['chattering']:.3g} A/s",
                       "SMC chatters; its control is less smooth",
                       smc["chattering"] > tv["chattering"], "chattering(SMC) > chattering(time-varying)"))
    smcd, tv = r["fig4.16-smcd"], r["fig4.16-tv"]
    c.append(Claim("fig4.16-smcd vs -tv", "max_abs_error_ss",
                   f"{mm(smcd['max_abs_error_ss'])} vs {mm(tv['max_abs_error_ss'])}",
                   "backstepping forces its error to a smaller neighbourhood than the SMC",
                   tv["max_abs_error_ss"] < smcd["max_abs_error_ss"],
                   "time-varying error < discontinuous-surface SMC error"))
    for fig, f in (("4.10", 5), ("4.11", 10), ("4.12", 15), ("4.13", 17)):
        m = r[f"fig{fig}"]
        c.append(Claim(f"fig{fig}", "rms_error", mm(m["rms_error"]),
                       f"eps1 = 3 tracks 0.05 m at {f} Hz", m["rms_error"] < 0.005 and not m["diverged"],
                       "rms error (last 30 %) < 10 % of the 0.05 m amplitude"))
    for name in ("fig4.17-tv", "fig4.17-smc", "fig4.17-smcd"):
        m = r[name]
        c.append(Claim(name, "max_abs_error_ss", mm(m["max_abs_error_ss"]),
                       "robust against the bounded disturbance 0.3 sin t",
                       m["max_abs_error_ss"] < 0.01 and not m["diverged"], "max |e| (last 30 %) < 10 mm"))
    div = [n for n, m in r.items() if m["diverged"]]
    c.append(Claim("all fig4.*", "diverged", f"{len(div)} of {len(r)}" + (f" ({', '.join(div)})" if div else ""),
                   "(simulator requirement) every Chapter 4 scenario runs at Ts = 1e-5",
                   not div, "no rollout diverged"))
    return c


def to_markdown(claims: list[Claim]) -> str:
    lines = ["| scenario | metric | measured | thesis says | criterion | holds |",
             "|---|---|---|---|---|---|"]
    for cl in claims:
        cells = [cl.scenario, cl.metric, cl.value, cl.thesis, cl.criterion, "yes" if cl.holds else "**no**"]
        lines.append("| " + " | ".join(x.replace("|", "\\|") for x in cells) + " |")
    return "\n".join(lines) + "\n"


def cmd_claims(args) -> int:
    from ._io import atomic_write_text, dumps

    results = run_all()
    claims = evaluate(results)
    md = to_markdown(claims)
    if args.out:
        atomic_write_text(args.out, "# Thesis claims, Chapter 4 (measured by `ehss claims`)\n\n" + md)
    if args.json:
        print(dumps({"metrics": results, "claims": [dataclasses.asdict(c) for c in claims]}))
    else:
        print(md, end="")
    return 0
