"""What every ``ehss`` command shares on the command line: the parser that refuses in one
line, the failure line, ``--set`` pairs, output paths; and for the run commands (``sweep``,
``tune``, ``bench``) the multi-process flags, the device count and the run folder.
No jax is imported here: ``ehss --help`` builds every parser from this module."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time

from ._validate import coordinator, out_dir, out_file
from .errors import ConfigError, one_line

EXIT_USAGE = 2


def fail(message: str) -> int:
    """One line on stderr, exit status 2."""
    print(f"ehss: error: {one_line(str(message))}", file=sys.stderr)
    return EXIT_USAGE


def warning(message: str) -> None:
    """One warning line on stderr."""
    print(f"ehss: warning: {one_line(str(message))}", file=sys.stderr)


@contextlib.contextmanager
def say_warnings():
    """The API's ``EhssWarning``s raised inside, printed as the CLI's one-line warnings."""
    import warnings

    from .checks import EhssWarning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", EhssWarning)
        yield
    for w in caught:
        if issubclass(w.category, EhssWarning):
            warning(str(w.message))
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)


class Parser(argparse.ArgumentParser):
    """An argument parser whose refusals are :func:`fail`'s one line."""

    def error(self, message):
        raise SystemExit(fail(f"{self.prog}: {message}"))


def parse_sets(items) -> dict:
    """``--set KEY=VALUE`` pairs, values unparsed; a key given twice is refused."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. controller.lam=20")
        key, value = item.split("=", 1)
        key = key.strip()
        if key in out:
            raise ConfigError(f"--set {key}: given twice ({out[key]!r}, then {value.strip()!r}); allowed: once")
        out[key] = value.strip()
    return out


def add_hardware_flag(p, default="ideal") -> None:
    """``--hardware NAME``: the valve, delay and sensors of a named profile (ehss_jax.hardware).
    With ``default=None`` (a run config) the flag stands for the config's ``hardware`` key and
    is written into the run folder's ``config.toml``."""
    from .hardware import PROFILES

    where = (f"default {default}" if default is not None else
             "the config's 'hardware' key, written into the run folder's config.toml")
    p.add_argument("--hardware", default=default, metavar="PROFILE",
                   help=f"hardware profile: {', '.join(PROFILES)} ({where}); explicit keys win")


def check_out_path(path, suffix: str | tuple, flag: str) -> None:
    """An output file's path, checked before any compute (see ``_validate.out_file``);
    ``suffix``: the one allowed, or a tuple of them."""
    out_file(path, suffix if isinstance(suffix, tuple) else (suffix,), flag)


def add_run_flags(p, devices_help="local devices to shard over (CPU: host devices)",
                  dry_run_help="print the plan and an estimated time; run nothing") -> None:
    """The flags every run command ends with: devices, dry run, figure format, progress bar,
    and the multi-process group."""
    p.add_argument("--devices", type=int, metavar="N", help=devices_help)
    p.add_argument("--dry-run", action="store_true", help=dry_run_help)
    p.add_argument("--format", choices=("png", "svg", "pdf"), default="png", help="figure format (default png)")
    add_dpi_flag(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    add_distributed(p)


def dpi_value(text: str) -> int:
    """``--dpi``: an integer in :data:`ehss_jax.plotting.DPI_RANGE`."""
    import argparse

    from .plotting import DPI_RANGE

    lo, hi = DPI_RANGE
    try:
        v = int(text)
    except ValueError:
        v = None
    if v is None or not lo <= v <= hi:
        raise argparse.ArgumentTypeError(f"{text!r}; allowed: an integer from {lo} to {hi} (dots per inch)")
    return v


def add_dpi_flag(p) -> None:
    p.add_argument("--dpi", type=dpi_value, metavar="N", help="raster figure resolution (default 300 dpi)")


def add_distributed(p) -> None:
    g = p.add_argument_group("multi-process (jax.distributed)")
    g.add_argument("--coordinator", metavar="HOST:PORT", help="coordinator address of process 0")
    g.add_argument("--num-processes", type=int, metavar="N", help="processes in the job (with --coordinator)")
    g.add_argument("--process-id", type=int, metavar="I", help="this process's index, 0 to N - 1")
    g.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() with cluster auto-detection (SLURM, ...)")


def default_out(name: str) -> str:
    return os.path.join("runs", f"{name}-{time.strftime('%Y%m%d-%H%M%S')}")


def run_folder(args, command: str) -> tuple:
    """``(out, config path)`` of ``ehss tune`` or ``bench`` from ``--out``, ``--resume`` and
    CONFIG, checked against each other; ``out`` is ``None`` until the config names it."""
    out_dir(args.out, "--out")
    out_dir(args.resume, "--resume")
    out, cfg_path = args.out, args.config
    if args.resume is not None:
        if not os.path.exists(os.path.join(args.resume, "config.toml")):
            raise ConfigError(f"--resume {args.resume}: no run there; allowed: a folder an earlier run wrote")
        if out and os.path.abspath(out) != os.path.abspath(args.resume):
            raise ConfigError("--resume DIR and --out DIR name different folders; give one")
        out = args.resume
        cfg_path = cfg_path or os.path.join(out, "config.toml")
        from .runspec import check_kind

        # The command's family here; the exact kind where the config says it (tune, bench).
        check_kind(out, command, *{"tune": ("compare", "front"), "bench": ("bench-tune",)}[command])
    if cfg_path is None:
        raise ConfigError(f"{command}: give CONFIG.toml (or --resume DIR)")
    return out, cfg_path


def resolve_devices(args) -> None:
    """Check ``--devices`` and the multi-process flags, set the host device count and
    start ``jax.distributed``: before anything touches the XLA backend (drawing
    samples does)."""
    if args.devices is not None and not 1 <= args.devices <= 4096:
        raise ConfigError(f"--devices: {args.devices}; allowed: a positive integer (at most the devices there are)")
    multi = [args.coordinator, args.num_processes, args.process_id]
    if any(v is not None for v in multi) and not all(v is not None for v in multi):
        raise ConfigError("--coordinator, --num-processes and --process-id go together")
    coordinator(args.coordinator)
    if args.num_processes is not None and args.num_processes < 1:
        raise ConfigError(f"--num-processes: {args.num_processes}; allowed: a positive integer")
    if args.num_processes is not None and not 0 <= args.process_id < args.num_processes:
        raise ConfigError(f"--process-id: {args.process_id}; allowed: 0 .. {args.num_processes - 1}")
    if args.coordinator is not None and args.distributed:
        raise ConfigError("--distributed and --coordinator: give one (auto-detection, or the address by hand)")
    if "XLA_FLAGS" not in os.environ:
        # One host device per core at most: more would be accepted by XLA and only contend.
        cores = os.cpu_count() or 1
        n = min(args.devices or cores, cores)
        os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={n}"
    if args.coordinator is not None or args.distributed:
        import jax

        try:
            if args.coordinator is not None:
                jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
            else:
                jax.distributed.initialize()
        except Exception as e:  # noqa: BLE001  (jax raises ValueError or RuntimeError by cluster type)
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ConfigError(f"jax.distributed.initialize failed ({first}); allowed: --distributed inside a "
                              "detected cluster (SLURM, ...), or --coordinator HOST:PORT with --num-processes "
                              "and --process-id") from None
    if args.devices is not None:
        import jax

        have = len(jax.local_devices())
        if args.devices > have:
            raise ConfigError(f"--devices: {args.devices}; allowed: at most {have}, the local devices there are")


def wait_for(path, timeout_s=600.0):
    t0 = time.time()
    while not os.path.exists(path):
        if time.time() - t0 > timeout_s:
            raise RuntimeError(f"{path} did not appear in {timeout_s:.0f} s")
        time.sleep(0.2)
