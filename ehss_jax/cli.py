"""``ehss`` command line: ``list``, ``show``, ``simulate``, ``sweep``, ``tune``, ``bench``, ``claims``.

Bad input is refused before any compute with one line on stderr and exit
status 2; nothing is written.
"""

from __future__ import annotations

import io
import os
import sys

from .errors import ConfigError

from ._runcli import Parser, add_dpi_flag, add_hardware_flag, check_out_path, fail, parse_sets, say_warnings


def cmd_list(args) -> int:
    from .scenarios import REGISTRY

    width = max(len(n) for n in REGISTRY)
    for name, spec in REGISTRY.items():
        print(f"{name:<{width}}  {spec.description}")
    return 0


def _format_table(metrics: dict) -> str:
    """One line per metric, with its unit; ``null`` where JSON has null (a window never
    reached, no divergence time)."""
    import math

    from .metrics import CAUSES, display, label

    lines = []
    for k, v in metrics.items():
        scale, unit = display(k)
        if isinstance(v, bool):
            s, unit = str(v).lower(), ""
        elif v is None or (isinstance(v, float) and not math.isfinite(v)):
            s, unit = "null", ""
        elif k == "diverged_cause":
            s, unit = f"{v} ({CAUSES.get(v, '?')})", ""
        elif isinstance(v, list):
            s = "[" + ", ".join(f"{a * scale:.6g}" for a in v) + "]"
        else:
            s = f"{v * scale:.6g}"
        lines.append(f"  {label(k):<20} {s} {unit}".rstrip())
    return "\n".join(lines)


def cmd_simulate(args) -> int:
    import numpy as np

    from .hardware import expand
    from .scenarios import build

    try:
        overrides = parse_sets(args.set)
        if args.set_file:
            from ._validate import read_set_file

            overrides = {**read_set_file(args.set_file), **overrides}  # explicit --set wins
        explicit = overrides
        overrides = expand(args.hardware, args.name, overrides)
        check_out_path(args.plot, (".png", ".svg", ".pdf"), "--plot")
        check_out_path(args.save_trajectory, ".npz", "--save-trajectory")
        scn = build(args.name, overrides)
        fine = None
        if args.ts_check:
            from .convergence import FACTOR

            ts = float(np.max(np.asarray(scn.sim.ts)))
            try:
                fine = build(args.name, {**overrides, "sim.ts": ts / FACTOR})
            except ConfigError as e:
                raise ConfigError(f"--ts-check: at Ts / {FACTOR} = {ts / FACTOR:g} s: {e}") from None
    except ConfigError as e:
        return fail(str(e))

    from ._io import atomic_write_bytes, dumps
    from .closed_loop import simulate

    want_traj = bool(args.plot or args.save_trajectory)
    with say_warnings():
        if want_traj:
            metrics, traj = simulate(scn, save_every=max(1, scn.n_steps // 5000), scenario=args.name)
        else:
            metrics = simulate(scn, scenario=args.name)
    check = None if fine is None else ts_check(metrics, simulate(fine, warn=False), scn, fine)
    result = {}
    for k, v in metrics.as_dict().items():
        v = v.tolist()
        result[k] = v if k != "diverged" else bool(v)
    if want_traj:
        traj = type(traj)(*(None if a is None else np.asarray(a) for a in traj))
        if args.save_trajectory:
            buf = io.BytesIO()
            arrays = {k: v for k, v in traj._asdict().items() if v is not None}
            # Names and units ride along: np.load(f)["meta"] is a JSON string.
            units = {"t": "s", "x": "x1 load pressure [Pa], x2 velocity [m/s], x3 position [m]",
                     "r": "m", "u": "A (the law's current, held over the period ending at t)",
                     "x_hat": "the observer's estimate of x, same units", "theta": "the estimates",
                     "i": "A (the valve's current at t: the spool's, or the delayed command)"}
            import json

            arrays["meta"] = np.array(json.dumps({"scenario": args.name, "overrides": overrides,
                                                  "units": {k: units[k] for k in arrays}}))
            np.savez(buf, **arrays)
            atomic_write_bytes(args.save_trajectory, buf.getvalue())
        if args.plot:
            from .plotting import plot_trajectory

            sets = ", ".join([f"--hardware {args.hardware}"] * (args.hardware != "ideal")
                             + [f"{k}={v}" for k, v in explicit.items()])
            plot_trajectory(traj, args.name + (f" ({sets})" if sets else ""), args.plot)
    if args.json:
        print(dumps({"scenario": args.name, "hardware": args.hardware, "overrides": overrides, "metrics": result,
                     **({} if check is None else {"ts_check": check})}))
    else:
        profile = {k: v for k, v in overrides.items() if k not in explicit}
        print(f"scenario {args.name}" + (f"\n  --hardware {args.hardware}: " + ", ".join(f"{k}={v}" for k, v in profile.items())
                                        if profile else "") + "".join(f"\n  --set {k}={v}" for k, v in explicit.items()))
        print(_format_table(result))
        if check is not None:
            print(ts_check_text(check))
    return 0


def ts_check(coarse, fine, scn, fine_scn) -> dict:
    """``--ts-check``: the metrics of :mod:`ehss_jax.convergence` at the run's Ts and at Ts / 10."""
    import numpy as np

    from .convergence import METRICS

    val = lambda m, k: (lambda v: v if np.isfinite(v) else None)(float(np.asarray(m.as_dict()[k])))  # noqa: E731
    return {"ts": [float(np.max(np.asarray(scn.sim.ts))), float(np.max(np.asarray(fine_scn.sim.ts)))],
            **{k: [val(coarse, k), val(fine, k)] for k in METRICS},
            "diverged": [bool(np.asarray(coarse.diverged)), bool(np.asarray(fine.diverged))]}


def ts_check_text(c: dict) -> str:
    from .convergence import ratio
    from .metrics import display, label

    L = [f"--ts-check: the same run at Ts = {c['ts'][0]:g} s and at Ts = {c['ts'][1]:g} s"
         + ("" if not any(c["diverged"]) else f" (diverged: {c['diverged'][0]} / {c['diverged'][1]})")]
    for k, (a, b) in ((k, v) for k, v in c.items() if k not in ("ts", "diverged")):
        sc, unit = display(k)
        q = ratio((a, b))
        fa = "-" if a is None else f"{sc * a:.4g}"
        fb = "-" if b is None else f"{sc * b:.4g}"
        L.append(f"  {label(k):<20} {fa:>11} {fb:>11} {unit:<6}" + ("" if q is None else f" ratio {q:.3g}"))
    return "\n".join(L)


def cmd_show(args) -> int:
    from ._io import dumps
    from ._validate import read_set_file
    from .show import demand, resolve, solve

    try:
        overrides = parse_sets(args.set)
        if args.set_file:
            overrides = {**read_set_file(args.set_file), **overrides}
        params, scn = resolve(args.name, overrides, args.hardware)
        solved = None if args.solve is None else solve(scn, args.solve)
    except ConfigError as e:
        return fail(str(e))
    dem = demand(scn)
    if args.json:
        print(dumps({"scenario": args.name, "parameters": params, "demand": dem,
                     **({} if solved is None else {"solve": solved})}))
        return 0
    from .scenarios import get_spec

    print(f"{args.name}: {get_spec(args.name).description}")

    def text(v) -> str:
        if isinstance(v, list):
            return "[" + ", ".join(f"{x:.4g}" if isinstance(x, float) else str(x) for x in v) + "]"
        return f"{v:.6g}" if isinstance(v, float) else str(v)

    values = {key: text(p["value"]) for key, p in params.items()}
    # Columns as wide as their longest entry: a kind (second_order) or a unit ("units of the
    # switched variable") wider than a fixed column pushed the rest of its line out of line.
    w, vw = max(map(len, params)), max(12, *map(len, values.values()))
    uw = max(len(p["unit"]) for p in params.values())
    for key, p in params.items():
        print(f"  {key:<{w}}  {values[key]:>{vw}} {p['unit']:<{uw}} {p['meaning']}  [{p['source']}]")
    if dem is not None:
        print(f"  sine reference demand at no disturbance: peak load pressure {dem['peak_pressure_over_Pd']:.2f} Pd "
              f"({dem['peak_pressure_Pa'] / 1e5:.1f} bar), peak flow {1e3 * dem['peak_flow_m3_s']:.3g} L/s, "
              f"at least {1e3 * dem['current_lower_bound_A']:.3g} mA of current (u_max {1e3 * dem['u_max_A']:.3g} mA)")
        verdict = "feasible" if dem["feasible"] else "INFEASIBLE"
        print(f"  {verdict}: with the load pressure across the valve the sine needs {1e3 * dem['current_needed_A']:.3g} mA "
              f"(u_max {1e3 * dem['u_max_A']:.3g} mA); the largest amplitude this frequency admits is "
              f"{1e3 * dem['largest_amplitude_m']:.3g} mm (limited by the {dem['limited_by']})")
    if solved is not None:
        print(solve_text(solved))
    return 0


def solve_text(s: dict) -> str:
    unit = {"reference.frequency": (1.0, "Hz"), "reference.amplitude": (1e3, "mm"), "plant.u_max": (1e3, "mA")}
    sc, u = unit.get(s["key"], (1.0, ""))
    which = "largest" if s["direction"] == "max" else "smallest"
    if s["value"] is None:
        return f"  --solve {s['key']}: no feasible value (limited by the {s['limited_by']}), every other number as shown"
    v = "unbounded" if s["value"] == float("inf") else f"{s['value'] * sc:.6g} {u}"
    return (f"  --solve {s['key']}: the {which} feasible value is {v}, limited by the {s['limited_by']} "
            "(necessary conditions at no disturbance, every other number as shown)")


def _claims(args) -> int:
    from .hardware import check

    try:
        check(args.hardware)
        check_out_path(args.out, ".md", "--out")  # before minutes of measuring
    except ConfigError as e:
        return fail(str(e))
    from .claims import cmd_claims

    return cmd_claims(args)


def main(argv=None) -> int:
    try:
        return _main(argv)
    except BrokenPipeError:  # a reader (head, less) left early: nothing more to say
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    except KeyboardInterrupt:
        # Every output is written atomically, so what is on disk is whole.
        from ._io import RUN

        if RUN[0]:
            cmd, out = RUN[0]
            print(f"ehss: interrupted; the finished work in {out} is kept; continue with "
                  f"'ehss {cmd} --resume {out}'", file=sys.stderr)
        else:
            print("ehss: interrupted; nothing was written", file=sys.stderr)
        sys.stderr.flush()
        # Exit now: unwinding with XLA's threads mid-computation can crash the interpreter.
        os._exit(130)


def _main(argv=None) -> int:
    parser = Parser(prog="ehss", description="Batch simulator for robust control of EHSS")
    sub = parser.add_subparsers(dest="command", parser_class=Parser)
    sub.required = True
    p = sub.add_parser("list", help="list the named scenarios")
    p.set_defaults(func=cmd_list)
    p = sub.add_parser("simulate", help="run one scenario")
    p.add_argument("name", help="a scenario, named after the thesis's figure (ehss list)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a parameter")
    p.add_argument("--set-file", metavar="FILE.toml",
                   help="a [set] table of overrides (e.g. an 'ehss tune' run's gains.toml); --set wins")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_hardware_flag(p)
    p.add_argument("--plot", metavar="FILE.png|.svg|.pdf",
                   help="write a figure of the position, error, current and pressure, with an observer's estimates "
                        "(.png, .svg or .pdf)")
    add_dpi_flag(p)
    p.add_argument("--save-trajectory", metavar="FILE.npz",
                   help="write t, x, r, u (and i, x_hat, theta) as .npz, about 5000 samples; units in its 'meta'")
    p.add_argument("--ts-check", action="store_true",
                   help="also run at Ts / 10 and print what the sample period changes (error, effort, chattering)")
    p.set_defaults(func=cmd_simulate)
    p = sub.add_parser("show", help="every parameter of a scenario: value, unit, meaning, source")
    p.add_argument("name", help="a scenario, named after the thesis's figure (ehss list)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a parameter")
    p.add_argument("--set-file", metavar="FILE.toml", help="a [set] table of overrides; --set wins")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--solve", metavar="KEY",
                   help="the largest reference.frequency or reference.amplitude, or the smallest plant.u_max, "
                        "at which the sine is feasible")
    add_hardware_flag(p)
    p.set_defaults(func=cmd_show)
    p = sub.add_parser("claims", help="measure the thesis's claims (chapters 4 to 6), each against its criterion")
    p.add_argument("--out", metavar="FILE.md", help="write the verdicts as a Markdown table")
    p.add_argument("--json", action="store_true", help="print one JSON object of metrics and verdicts")
    add_hardware_flag(p)
    p.set_defaults(func=_claims)
    try:
        from .sweep.cli import add_parser as add_sweep
    except ImportError:  # pragma: no cover
        add_sweep = None
    if add_sweep is not None:
        add_sweep(sub)
        from .tune.cli import add_parser as add_tune
        from .bench.cli import add_parser as add_bench

        add_tune(sub)
        add_bench(sub)
    args = parser.parse_args(argv)
    if getattr(args, "dpi", None) is not None:
        from .plotting import set_dpi

        set_dpi(args.dpi)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
