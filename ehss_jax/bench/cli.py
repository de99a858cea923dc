"""``ehss bench``: paired benchmark tables of the laws, thesis and tuned gains."""

from __future__ import annotations

import json
import os
import sys
import time

from .._runcli import add_hardware_flag, add_run_flags, default_out, fail, resolve_devices, run_folder, warning
from ..errors import ConfigError


def add_parser(sub):
    p = sub.add_parser("bench", help="benchmark the laws on paired draws over a list of conditions (TOML config)")
    p.add_argument("config", nargs="?", help="CONFIG.toml (optional with --resume DIR)")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/<config-name>-<timestamp>)")
    p.add_argument("--resume", metavar="DIR", help="skip the finished chunks of the bench in DIR")
    add_hardware_flag(p, None)
    p.add_argument("--tune", action="store_true",
                   help="first tune every law inside the bench (the config's [tune] table: one method, budget and "
                        "objective for all, on training draws of the bench's conditions), then bench it on fresh draws")
    add_run_flags(p, dry_run_help="print the plan; run nothing")
    p.set_defaults(func=cmd_bench)


def _sweep_overhead_s(plan, n_devices) -> float:
    """What one sweep of the bench costs beyond its compute and compiles (its folder, plan,
    config, batches built from the draws, chunk files with their digests, and the two merges:
    the sweep's own and the bench's), measured on the bench's first sweep: run into a
    temporary folder on compiled programs, its wall time minus its compute, timed alone."""
    import tempfile

    import jax

    from ..closed_loop import simulate_batch
    from ..sweep import run as sweep_run

    runner = sweep_run.Runner(plan, n_devices)
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(2):  # the first run compiles
            d = os.path.join(tmp, str(i))
            t0 = time.perf_counter()
            sweep_run.prepare_dir(plan, d, False, [])
            sweep_run.execute(plan, d, runner, progress=False)
            sweep_run.merge(plan, d)
            sweep_run.merge(plan, d)
            wall = time.perf_counter() - t0
    batches = [runner.place_batch(runner.batch_for(c)) for c in plan.chunks]
    t0 = time.perf_counter()
    for b in batches:
        jax.block_until_ready(simulate_batch(b, warn=False))
    return max(0.0, wall - (time.perf_counter() - t0))


def _dry_run(cfg, ps, n_devices, bt=None) -> int:
    """The plan, plus an estimate: each compiled structure calibrated on its first chunk (its
    rate and its compile time, as the sweep's dry run does: an observer or a random
    disturbance steps far slower than a constant one), plus each sweep's files, measured on
    the bench's first sweep. Every sweep of a bench has the config's chunk size, so one
    runner's width holds for all."""
    import numpy as np

    from ..sweep.run import Runner, calibrate, structure_of

    chunks = [(p, c, structure_of(p, c)) for *_, p in ps for c in p.chunks]
    first = {}
    for p, c, s in chunks:
        first.setdefault(s, (p, c))
    cal = {s: calibrate(Runner(p, n_devices), c) for s, (p, c) in first.items()}  # structure -> (rate, compile s)
    runner = Runner(ps[0][3], n_devices)
    width = runner.width
    steps = [width * p.n_steps[c.structural] for p, c, _ in chunks]
    compute = sum(n / cal[s][0] for n, (_, _, s) in zip(steps, chunks))
    compiles = sum(t for _, t in cal.values())
    per_sweep = _sweep_overhead_s(ps[0][3], n_devices)
    est = compute + compiles + len(ps) * per_sweep
    # What the tuning and margin estimates take as the bench's speed: its steps over its compute.
    rate, t_compile = sum(steps) / compute, compiles / len(cal)
    info = {"conditions": len(cfg.conditions), "entries": [f"{a}/{b}" for a, b in cfg.entries],
            "sweeps": len(ps), "rollouts": sum(p.rollouts for *_, p in ps),
            "rollout_steps": sum(p.rollout_steps for *_, p in ps), "structures": len(cal),
            "devices": len(runner.devices), "calibrated_structures": len(cal),
            "calibration_rollout_steps_per_s": min(r for r, _ in cal.values()), "calibration_compile_s": t_compile,
            "sweep_overhead_s": per_sweep, "estimated_s": est}
    if bt is not None:
        from .tune import estimate_s

        t_tune = estimate_s(cfg, bt, rate, t_compile)
        # The tuned gain set adds one sweep per law and condition, like the thesis one.
        info.update(tuning_estimated_s=t_tune, tuning_budget_fpe_per_law=bt.budget, tuning_method=bt.method,
                    estimated_s=2 * est + t_tune)
    if cfg.margins:
        from ..scenarios import STRUCTURAL_NUMERIC
        from .margin import rollouts

        # Each margin's sweeps: at most the grid and every bisection round, each at the
        # calibrated rate (one compile more per structure, the key's values a structure each
        # where the key is structural, as sim.delay is).
        steps = float(np.mean([p.rollout_steps / p.rollouts for *_, p in ps]))
        n_roll = sum(rollouts(cfg, m) for m in cfg.margins)
        n_struct = sum(len({structure_of(p, c) for cond, *_, p in ps if cond in m.on(cfg.conditions) for c in p.chunks})
                       * (len(m.grid()) + m.bisections if m.key in STRUCTURAL_NUMERIC else 1) for m in cfg.margins)
        t_margin = n_roll * steps / rate + n_struct * t_compile
        info.update(margin_rollouts_at_most=n_roll, margin_estimated_s=t_margin,
                    estimated_s=info["estimated_s"] + t_margin)
    print(json.dumps(info, indent=1))
    return 0


def cmd_bench(args) -> int:
    try:
        out, cfg_path = run_folder(args, "bench")
        if args.resume is not None:
            from ..runspec import check_kind

            check_kind(out, "bench-tune" if args.tune else "bench")
        resolve_devices(args)
        from .config import load
        from .run import plans

        cfg = load(cfg_path, args.hardware)
        bt = None
        if args.tune:
            from .tune import parse as parse_tune

            bt = parse_tune(cfg.tune, cfg)
        elif cfg.tune is not None and not (cfg.rank_by == "objective" and set(cfg.tune) == {"objective"}):
            raise ConfigError("tune: a [tune] table without --tune; allowed: 'ehss bench CONFIG --tune' (it tunes every "
                              "law first), the config without [tune], or only [[tune.objective]] with rank_by = "
                              "\"objective\"")
        ps = plans(cfg)
        if out is None:
            out = default_out(cfg.name)
        if args.dry_run:
            return _dry_run(cfg, ps, args.devices, bt)
        import jax

        if bt is not None and jax.process_count() > 1:
            raise ConfigError("--tune: one process only; allowed: --tune without jax.distributed")
        import jax

        from .run import prepare_dir

        if jax.process_index() == 0:
            prepare_dir(cfg, out, args.resume is not None, jax.devices(), ps, tuned=bt is not None)
            if bt is not None and args.resume is not None:
                from .tune import check_resume

                check_resume(cfg, bt, out)
    except ConfigError as e:
        return fail(str(e))

    import jax

    from .report import write_outputs
    from .run import execute
    from .stats import summarize

    pi, pc = jax.process_index(), jax.process_count()
    n = sum(p.rollouts for *_, p in ps)
    if pi == 0:
        tuned = (f", after tuning every law ({bt.method}, {bt.budget} fpe each) and adding its 'tuned' set"
                 if bt is not None else "")
        print(f"bench {cfg.name}: {len(cfg.conditions)} conditions x {len(cfg.entries)} entries, {n} rollouts "
              f"in {len(ps)} sweeps{tuned} -> {out}", file=sys.stderr)
    from .._io import RUN

    RUN[0] = ("bench", out)
    t0 = time.perf_counter()
    tuning = None
    if bt is not None:
        from .tune import run_tuning, with_tuned

        tuning = run_tuning(cfg, bt, out, args.resume is not None, args.devices, progress=not args.no_progress)
        cfg = with_tuned(cfg, tuning)
        ps = plans(cfg)
    table = execute(cfg, out, args.devices, pi, pc, progress=not args.no_progress, ps=ps)
    if pi != 0:
        return 0
    S = summarize(cfg, table)
    S["gains"] = entry_gains(cfg)
    if tuning is not None:
        S["tuning"] = {"method": bt.method, "budget_fpe": bt.budget, "n_train": bt.n_train, "across": bt.across,
                       "alpha": bt.alpha if bt.across == "cvar" else None,
                       "objective": [t.label + (f" x {t.weight:g}" if t.weight != 1 else "")
                                     for t in bt.configs[cfg.controllers[0]][0].objective],
                       "laws": {law: {k: v for k, v in r.items() if k not in ("fingerprint", "u")}
                                for law, r in tuning.items()}}
    if cfg.margins:
        from .margin import run as run_margin

        S["margins"] = run_margin(cfg, out, args.devices, progress=not args.no_progress)
    S["warnings"] = bench_warnings(out, ps)
    if tuning is not None:
        from .tune import tuning_warnings

        S["warnings"] += tuning_warnings(bt, tuning, S)
    for w in S["warnings"]:
        warning(w)
    S["wall_s"] = time.perf_counter() - t0
    write_outputs(cfg, S, table, out, args.format)
    print(f"done in {S['wall_s']:.1f} s: {out}/bench.md", file=sys.stderr)
    return 0


def entry_gains(cfg) -> dict:
    """``entry -> gains text`` (:func:`ehss_jax.show.gains_text`) on the first condition."""
    from ..show import gains_text, law_gains

    cond = cfg.conditions[0]
    return {f"{law}/{g}": gains_text(law_gains(cond.scenario, law, {**cond.fixed, **cfg.gains[law][g]}))
            for law, g in cfg.entries}


def bench_warnings(out: str, ps: list) -> list[str]:
    """The sweep's checks (settings and results) of every sweep of the bench, each message once
    with the conditions it came from."""
    import os

    import pyarrow.parquet as pq

    from ..sweep.run import result_warnings, sweep_warnings
    from .run import sub_dir

    where: dict = {}
    for cond, g, sid, plan in ps:
        table = pq.read_table(os.path.join(sub_dir(out, cond, sid), "results.parquet"))
        for w in sweep_warnings(plan) + result_warnings(plan, table):
            law, _, msg = w.partition(": ")
            where.setdefault((f"{law}/{g}", msg), []).append(cond.name)
    n = len({cond.name for cond, *_ in ps})
    return [f"{entry}: {msg} ({'every condition' if len(set(cs)) == n else ', '.join(dict.fromkeys(cs))})"
            for (entry, msg), cs in where.items()]
