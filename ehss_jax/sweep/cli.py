"""``ehss sweep``: Monte Carlo robustness sweeps from a TOML config."""

from __future__ import annotations

import json
import os
import sys
import time

from .._runcli import add_hardware_flag, add_run_flags, default_out, fail, resolve_devices, wait_for, warning
from .._validate import MAX_CHUNK, out_dir, sizes
from ..errors import ConfigError


def add_parser(sub):
    p = sub.add_parser("sweep", help="run a Monte Carlo robustness sweep from a TOML config")
    p.add_argument("config", nargs="?", help="CONFIG.toml (optional with --resume DIR or --merge DIR)")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/<config-name>-<timestamp>)")
    p.add_argument("--resume", nargs="?", const=True, metavar="DIR",
                   help="skip finished chunks of the sweep in DIR (or in --out)")
    p.add_argument("--merge", metavar="DIR", help="only assemble results, summary and plots of DIR")
    p.add_argument("--set-file", metavar="FILE.toml",
                   help="a [set] table (e.g. an 'ehss tune' run's gains.toml) under the config's [set]")
    p.add_argument("--chunk-size", type=int, metavar="N", help="rollouts per compiled call (overrides config)")
    add_hardware_flag(p, None)
    add_run_flags(p)
    p.set_defaults(func=cmd_sweep)


def _resolve(args):
    """(config path, out dir, resume?) after checking the flags against each other."""
    for flag in ("out", "merge"):
        out_dir(getattr(args, flag), f"--{flag}")
    if isinstance(args.resume, str):
        out_dir(args.resume, "--resume")
    if args.merge:
        if args.dry_run:
            raise ConfigError("--dry-run and --merge: --merge writes the summary; allowed: one of them")
        if not os.path.exists(os.path.join(args.merge, "plan.json")):
            raise ConfigError(f"--merge {args.merge}: no plan.json there; allowed: a folder an earlier sweep wrote")
        cfg = args.config or os.path.join(args.merge, "config.toml")
        return cfg, args.merge, True
    out, resume = args.out, False
    if args.resume is not None:
        resume = True
        if isinstance(args.resume, str):
            if args.out and os.path.abspath(args.out) != os.path.abspath(args.resume):
                raise ConfigError("--resume DIR and --out DIR name different folders; give one")
            out = args.resume
        if out is None:
            raise ConfigError("--resume: name the folder, --resume DIR")
        if not os.path.exists(os.path.join(out, "plan.json")):
            raise ConfigError(f"--resume {out}: no plan.json there; allowed: a folder an earlier sweep wrote")
    cfg = args.config
    if cfg is None:
        if resume:
            cfg = os.path.join(out, "config.toml")
        else:
            raise ConfigError("sweep: give CONFIG.toml (or --resume DIR / --merge DIR)")
    if args.chunk_size is not None and args.chunk_size <= 0:
        raise ConfigError(f"--chunk-size: {args.chunk_size}; allowed: a positive integer")
    if args.chunk_size is not None:
        sizes(0, 1, 0, args.chunk_size, "--chunk-size")
    return cfg, out, resume


def cmd_sweep(args) -> int:
    try:
        cfg_path, out, resume = _resolve(args)
        resolve_devices(args)
        from . import config as C
        from .plan import make_plan

        cfg = C.load(cfg_path, args.set_file, args.hardware)
        chunk_size = args.chunk_size
        meta = os.path.join(out, "plan.json") if out else None
        if chunk_size is None and resume and meta and os.path.exists(meta):
            from .run import read_plan_meta

            chunk_size = read_plan_meta(out).get("chunk_size")  # resume with the chunking it started with
            if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or not 1 <= chunk_size <= MAX_CHUNK:
                raise ConfigError(f"--resume {out}: plan.json is corrupt; allowed: a folder an earlier sweep wrote")
        if chunk_size:
            import dataclasses

            cfg = dataclasses.replace(cfg, chunk_size=int(chunk_size))
        plan = make_plan(cfg)
        if out is None:
            out = default_out(cfg.name)
        if args.merge:
            from .run import check_matches

            check_matches(plan, out, "--merge")
            return _finish(plan, out, args.format)
    except ConfigError as e:
        return fail(str(e))

    import jax

    from .run import Runner, execute, prepare_dir, wait_for_chunks

    runner = Runner(plan, args.devices)
    if args.dry_run:
        return _dry_run(plan, runner)
    pi, pc = jax.process_index(), jax.process_count()
    try:
        if pi == 0:
            prepare_dir(plan, out, resume, runner.devices)
        else:
            wait_for(os.path.join(out, "plan.json"))
            prepare_dir(plan, out, True, runner.devices, owner=False)
    except ConfigError as e:
        return fail(str(e))
    from .run import sweep_warnings

    warns = sweep_warnings(plan)
    if pi == 0:
        for w in warns:
            print(f"ehss: warning: {w}", file=sys.stderr)
    from .._io import RUN

    RUN[0] = ("sweep", out)
    print(f"sweep {cfg.name}: {plan.rollouts} rollouts in {len(plan.chunks)} chunks on "
          f"{len(runner.devices)} {jax.default_backend()} device(s) -> {out}", file=sys.stderr)
    t0 = time.perf_counter()
    execute(plan, out, runner, pi, pc, progress=not args.no_progress)
    if pi != 0:
        return 0
    wait_for_chunks(plan, out)
    rc = _finish(plan, out, args.format, warns)
    print(f"done in {time.perf_counter() - t0:.1f} s: {out}/summary.md", file=sys.stderr)
    return rc


def _finish(plan, out, fmt: str = "png", warnings: list | None = None) -> int:
    from .._io import atomic_write_text, dumps
    from .plots import make_plots
    from .run import merge, result_warnings, sweep_warnings
    from .summary import summarize, to_markdown
    from .tables import csv_text, latex

    table = merge(plan, out)
    summary = summarize(plan.cfg, table)
    late = result_warnings(plan, table)
    for w in late:
        warning(w)
    summary["warnings"] = (sweep_warnings(plan) if warnings is None else warnings) + late
    atomic_write_text(os.path.join(out, "summary.json"), dumps(summary, indent=1))
    atomic_write_text(os.path.join(out, "summary.md"), to_markdown(summary))
    atomic_write_text(os.path.join(out, "summary.csv"), csv_text(summary))
    atomic_write_text(os.path.join(out, "summary.tex"), latex(summary))
    make_plots(plan.cfg, table, out, fmt)
    return 0


def _dry_run(plan, runner) -> int:
    """Plan, plus an estimate from a short calibration run of each structure's first chunk (a
    random disturbance, for one, compiles slower and steps 17x slower than a constant one on
    the default sweep: one calibration for all would miss it)."""
    from .run import calibrate, structures

    first = {}
    for c in plan.chunks:
        first.setdefault(c.structural, c)
    cal = {s: calibrate(runner, c) for s, c in first.items()}  # structural -> (rate, compile s)
    structs = structures(plan)
    est = (sum(runner.width * plan.n_steps[c.structural] / cal[c.structural][0] for c in plan.chunks)
           + sum(cal[s[3]][1] for s in structs))
    info = {"rollouts": plan.rollouts, "chunks": len(plan.chunks), "chunk_width": runner.width,
            "structures": len(structs), "sample_periods": sorted(set(plan.n_steps.values())),
            "rollout_steps": plan.rollout_steps, "devices": len(runner.devices),
            "calibrated_structures": len(cal),
            "calibration_rollout_steps_per_s": min(r for r, _ in cal.values()), "estimated_s": est}
    print(json.dumps(info, indent=1))
    return 0
