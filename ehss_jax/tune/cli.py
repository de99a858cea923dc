"""``ehss tune``: robust gradient-based gain tuning from a TOML config."""

from __future__ import annotations

import json
import os
import sys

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
            from .portfolio import METHODS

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
                  f"by {cfg.method}, {cfg.budget or 'the default'} fpe each (single rollouts) on {cfg.n_train} training draws")
    elif args.compare:
        from .compare import compare as run

        banner = "every method on the same draws and budget"
    else:
        plan = (f"{cfg.steps} steps x {cfg.n_train} draws" if cfg.budget is None else
                f"a budget of {cfg.budget} forward-pass equivalents (single rollouts) on {cfg.n_train} training draws")
        banner = f"by {cfg.method}, {len(cfg.params)} gains, {plan}"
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
    """The plan and its estimate (:mod:`ehss_jax.tune.estimate`), one JSON object."""
    from .estimate import estimate

    print(json.dumps(estimate(cfg, n_devices, compare), indent=1))
    return 0
