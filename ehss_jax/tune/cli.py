"""``ehss tune``: robust gradient-based gain tuning from a TOML config."""

from __future__ import annotations

import json
import os
import sys
import time

from .._runcli import add_run_flags, check_out_path, default_out, fail, resolve_devices, run_folder
from ..errors import ConfigError


def add_parser(sub):
    p = sub.add_parser("tune", help="tune a law's gains by gradients over Monte Carlo draws (TOML config)")
    p.add_argument("config", nargs="?", help="CONFIG.toml (optional with --resume DIR)")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/<config-name>-<timestamp>)")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    p.add_argument("--set-file", metavar="FILE.toml", help="a [set] table (e.g. gains.toml) under the config's [set]")
    p.add_argument("--gains", metavar="FILE.toml", help="also write the tuned gains.toml to FILE.toml")
    p.add_argument("--compare", action="store_true",
                   help="run every method (gradient, guided_es, alpha, cmaes, random; 3 seeds for the stochastic "
                        "ones) on the same draws and budget: compare.md, compare.json, plots/compare.png")
    add_run_flags(p, devices_help="local devices to shard the draws over (CPU: host devices)")
    p.set_defaults(func=cmd_tune)


def cmd_tune(args) -> int:
    try:
        out, cfg_path = run_folder(args, "tune")
        check_out_path(args.gains, ".toml", "--gains")
        if args.compare and args.gains:
            raise ConfigError("--gains: not with --compare; allowed: --compare alone (it writes gains-<method>.toml "
                              "per method)")
        resolve_devices(args)
        from .config import load

        cfg = load(cfg_path, args.set_file)
        if cfg.front is not None and (args.compare or args.gains):
            raise ConfigError(f"{'--compare' if args.compare else '--gains'}: not with a [tune.front] config; allowed: "
                              "the front alone (it writes gains-<limit>.toml per point)")
        if args.compare:
            from .config import check_budget
            from .methods import METHODS

            check_budget(cfg, METHODS)  # every method runs within the same budget
        if out is None:
            out = default_out(cfg.name)
        if args.resume is not None:
            from .run import check_resume

            check_resume(out, cfg, args.compare)
            if cfg.front is not None:
                from .front import check_resume as check_points

                check_points(out, cfg)
            elif args.compare:
                from .compare import check_resume as check_runs

                check_runs(out, cfg)
        first = args.process_id in (None, 0)  # under jax.distributed, process 0 owns the folder
        if first and args.resume is None and os.path.exists(os.path.join(out, "config.toml")):
            raise ConfigError(f"--out {out}: already holds a tuning run; allowed: a new folder, or --resume {out}")
    except ConfigError as e:
        return fail(str(e))

    import jax

    from .run import tune

    if args.dry_run:
        return _dry_run(cfg, args.devices, args.compare)
    if jax.process_index() != 0:
        # One optimisation over every process's devices; process 0 reports and writes.
        try:
            tune(cfg, out, resume=args.resume is not None, progress=False)
        except ConfigError as e:
            return fail(str(e))
        return 0
    from .._io import RUN
    from .run import prepare_dir, run_devices

    try:
        # The folder is taken (locked, its config written) before the banner, so that a refusal
        # (another process holds it) is the only line.
        prepare_dir(cfg, out, args.resume is not None, run_devices(args.devices), args.compare)
    except ConfigError as e:
        return fail(str(e))
    RUN[0] = ("tune", out)
    run = tune
    if cfg.front is not None:
        from .front import run_front as run

        banner = (f"a front of {len(cfg.front.limits)} limits on {cfg.front.label} and the unconstrained point, "
                  f"by {cfg.method}, {cfg.budget or 'the default'} fpe each x {cfg.n_train} draws")
    elif args.compare:
        from .compare import compare as run

        banner = "every method on the same draws and budget"
    else:
        plan = f"{cfg.steps} steps" if cfg.budget is None else f"a budget of {cfg.budget} forward-pass equivalents"
        banner = f"by {cfg.method}, {len(cfg.params)} gains, {plan} x {cfg.n_train} draws"
    print(f"tune {cfg.name}{' --compare' if args.compare else ''}: {cfg.controller} on {cfg.scenario}, {banner} "
          f"-> {out}", file=sys.stderr)
    try:
        result = run(cfg, out, resume=args.resume is not None, n_devices=args.devices,
                     progress=not args.no_progress, fmt=args.format, prepared=True)
    except ConfigError as e:
        return fail(str(e))
    if cfg.front is not None:
        for r in result["points"]:
            print(f"  {r['point']:>13s}: held-out {result['front']['label']} {r['front_value']:.4g}"
                  f"{'' if r['met'] else ' (limit NOT met)'}, objective {r['test_objective']:.5g}", file=sys.stderr)
        print(f"{out}/front.md", file=sys.stderr)
        return 0
    if args.compare:
        for name, m in result["methods"].items():
            print(f"  {name:10s} held-out {m['test_final_median']:.5g} at {m['fpe']:.0f} fpe", file=sys.stderr)
        print(f"{out}/compare.md", file=sys.stderr)
        return 0
    if args.gains:
        from .._io import atomic_write_text

        with open(os.path.join(out, "gains.toml")) as f:
            atomic_write_text(args.gains, f.read())
    for w in result["warnings"]:
        print(f"ehss: warning: {w}", file=sys.stderr)
    o, b = result["objective"], result["baseline"]
    base = "" if b["test_final"] is None else f"; {b['method']} baseline {b['test_final']:.5g}"
    print(f"held-out objective {o['test_initial']:.5g} -> {o['test_final']:.5g}{base}; {result['wall_s']:.1f} s: "
          f"{out}/tune.md", file=sys.stderr)
    return 0


def _dry_run(cfg, n_devices, compare: bool = False) -> int:
    """The plan, and an estimate. Calibrated, each timed after its compile: the surrogate's
    gradient call on the training draws (on a short horizon, scaled to the full one), and the
    deployed law's forward call at the full horizon, for one gain set and for a population's
    batch of them. Counted: every run the command makes (the method and
    its baseline; under ``--compare`` every method and seed; under ``[tune.front]`` one run
    per point), each at its budget in forward-pass equivalents (one fpe: one deployed
    rollout), their held-out evaluations, the cost probe, the chaos measurement, the gradient
    checks, and a compile per program (forward, gradient, held-out, a population's batch,
    each chaos horizon)."""
    import dataclasses

    import jax

    from .compare import CURVE_POINTS, planned
    from .methods import METHODS
    from .problem import TRAIN
    from .run import Tuner

    spec_tf = cfg.t_final()
    ts = float(cfg.fixed.get("sim.ts", __import__("ehss_jax.scenarios", fromlist=["get_spec"]).get_spec(cfg.scenario).ts))
    h_cal = min(spec_tf, 2000 * ts)
    scale = spec_tf / h_cal
    tuner = Tuner(dataclasses.replace(cfg, curriculum=()), n_devices)
    b, real, _ = tuner.problem.batch(TRAIN, h_cal)
    u = tuner.place(jax.numpy.asarray(tuner.u0))
    phis = tuner.phis(0)

    def timed(f, factor=1.0):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        t_compile = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        return t_compile, (time.perf_counter() - t0) * factor

    if cfg.front is not None:
        runs = [cfg.method] * (len(cfg.front.limits) + 1)
        held_out = 2 * len(runs)
    elif compare:
        runs = [name for name, _ in planned()]
        held_out = CURVE_POINTS * len(runs) + 1
    else:
        runs = [cfg.method] + ([cfg.baseline] if cfg.baseline != "none" else [])
        held_out = 4
    c_grad, t_grad = timed(lambda: tuner.grad_fn(u, b, real, phis).g, scale)
    # The deployed law at the full horizon: one gain set (a descent's evaluation), and a
    # population's batch of them (CMA-ES's generation: one call for every candidate).
    bf, realf, _ = tuner.problem.batch(TRAIN)
    c_fwd, t_fwd = timed(lambda: tuner.evaluate([tuner.u0], bf, realf)[0])
    t_roll = t_fwd / cfg.n_train  # one fpe [s], evaluated one gain set at a time
    pops = {r: METHODS[r].population(len(cfg.params), cfg) for r in set(runs) if hasattr(METHODS[r], "population")}
    t_pop = {}
    for r, n in pops.items():
        c, t = timed(lambda n=n: tuner.evaluate([tuner.u0] * n, bf, realf)[0])
        t_pop[r] = (c, t / (n * cfg.n_train))  # (its compile, one fpe inside a generation)
    fpe_per_grad = cfg.fpe_per_grad_rollout or t_grad / t_fwd
    budget = cfg.budget if cfg.budget is not None else cfg.steps * cfg.n_train * (fpe_per_grad + 1.5)
    horizons = [h for h in (0.1, 0.25, 0.5, 1.0, 2.0) if h < spec_tf] + [spec_tf] if cfg.chaos else []
    fixed = (3 * (t_fwd + t_grad)  # the cost probe: the best of three of each
             + sum(h / spec_tf for h in horizons) * t_grad  # the chaos measurement
             + 2 * 2 * len(cfg.params) * t_fwd)  # central differences at the first and last step
    compiles = c_fwd * 2 + sum(c for c, _ in t_pop.values()) + c_grad * (1 + len(horizons))
    est = (sum(budget * (t_pop[r][1] if r in t_pop else t_roll) for r in runs)
           + held_out * cfg.n_test * t_roll + fixed + compiles)
    steps = cfg.steps if cfg.budget is None else None
    info = {"controller": cfg.controller, "scenario": cfg.scenario, "method": cfg.method, "optimizer": cfg.optimizer,
            "params": cfg.keys,
            "gradient_mode": tuner.problem.mode, "steps": steps, "budget_fpe": cfg.budget, "n_train": cfg.n_train,
            "n_test": cfg.n_test, "starts": cfg.starts, "screen": cfg.screen, "sample_periods": int(round(spec_tf / ts)),
            "baseline": cfg.baseline, "devices": len(tuner.devices), "runs": len(runs),
            "calibration_s_per_forward": t_fwd, "calibration_s_per_gradient": t_grad,
            "calibration_compile_s": {"forward": c_fwd, "gradient": c_grad},
            "estimated_s": est}
    print(json.dumps(info, indent=1))
    return 0
