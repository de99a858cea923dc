"""``ehss bench``: paired benchmark tables of the laws, thesis and tuned gains."""

from __future__ import annotations

import json
import os
import sys
import time


def add_parser(sub):
    p = sub.add_parser("bench", help="benchmark the laws on paired draws over a list of conditions (TOML config)")
    p.add_argument("config", nargs="?", help="CONFIG.toml (optional with --resume DIR)")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/<config-name>-<timestamp>)")
    p.add_argument("--resume", metavar="DIR", help="skip the finished chunks of the bench in DIR")
    p.add_argument("--devices", type=int, metavar="N", help="local devices to shard over (CPU: host devices)")
    p.add_argument("--dry-run", action="store_true", help="print the plan; run nothing")
    p.add_argument("--no-progress", action="store_true")
    g = p.add_argument_group("multi-process (jax.distributed)")
    g.add_argument("--coordinator", metavar="HOST:PORT", help="coordinator address of process 0")
    g.add_argument("--num-processes", type=int, metavar="N")
    g.add_argument("--process-id", type=int, metavar="I")
    g.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() with cluster auto-detection (SLURM, ...)")
    p.set_defaults(func=cmd_bench)


def _fail(msg):
    from ..cli import _fail as fail

    return fail(msg)


def cmd_bench(args) -> int:
    from ..scenarios import ConfigError
    from ..sweep.cli import _resolve_devices

    try:
        from .. import _validate

        _validate.out_dir(args.out, "--out")
        _validate.out_dir(args.resume, "--resume")
        if args.resume is not None and not os.path.exists(os.path.join(args.resume, "config.toml")):
            raise ConfigError(f"--resume {args.resume}: no run there; allowed: a folder an earlier run wrote")
        out, cfg_path = args.out, args.config
        if args.resume is not None:
            if out and os.path.abspath(out) != os.path.abspath(args.resume):
                raise ConfigError("--resume DIR and --out DIR name different folders; give one")
            out = args.resume
            cfg_path = cfg_path or os.path.join(out, "config.toml")
        if cfg_path is None:
            raise ConfigError("bench: give CONFIG.toml (or --resume DIR)")
        _resolve_devices(args)
        from .config import load
        from .run import plans

        cfg = load(cfg_path)
        ps = plans(cfg)
        if out is None:
            out = os.path.join("runs", f"{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}")
        if args.dry_run:
            info = {"conditions": len(cfg.conditions), "entries": [f"{a}/{b}" for a, b in cfg.entries],
                    "sweeps": len(ps), "rollouts": sum(p.rollouts for *_, p in ps),
                    "rollout_steps": sum(p.rollout_steps for *_, p in ps),
                    }
            print(json.dumps(info, indent=1))
            return 0
        import jax

        from .run import prepare_dir

        if jax.process_index() == 0:
            prepare_dir(cfg, out, args.resume is not None, jax.devices())
    except ConfigError as e:
        return _fail(str(e))

    import jax

    from .report import write_outputs
    from .run import execute
    from .stats import summarize

    pi, pc = jax.process_index(), jax.process_count()
    n = sum(p.rollouts for *_, p in ps)
    if pi == 0:
        print(f"bench {cfg.name}: {len(cfg.conditions)} conditions x {len(cfg.entries)} entries, {n} rollouts "
              f"in {len(ps)} sweeps -> {out}", file=sys.stderr)
    from .._io import RUN

    RUN[0] = ("bench", out)
    t0 = time.perf_counter()
    table = execute(cfg, out, args.devices, pi, pc, progress=not args.no_progress)
    if pi != 0:
        return 0
    S = summarize(cfg, table)
    S["wall_s"] = time.perf_counter() - t0
    write_outputs(cfg, S, table, out)
    print(f"done in {S['wall_s']:.1f} s: {out}/bench.md", file=sys.stderr)
    return 0
