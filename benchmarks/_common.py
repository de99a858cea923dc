"""What the benchmarks share: the CPU host-device count, set before jax is imported,
and sharding a batch of scenarios over every local device."""

from __future__ import annotations

import argparse
import importlib.util
import os

# The shipped sweep configs, and the five tune configs of issue 17's criterion.
SWEEPS = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "sweeps"))
CRITERION_CONFIGS = ["tune-bs-tv.toml", "tune-bs-tv-smooth.toml", "tune-bs-const-smooth.toml", "tune-smc-smooth.toml",
                     "tune-smcd-smooth.toml"]

# The independent yardstick (outside the repository, beside it): every speed is a ratio to it.
YARDSTICK = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared",
                                          "bench", "yardstick.py"))


def load_yardstick(path: str = YARDSTICK):
    """The yardstick's module (its ``rollout(dkl, d, n, dt, umax)``), loaded from ``path``."""
    spec = importlib.util.spec_from_file_location("yardstick", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def parse_args(doc: str, add_arguments) -> argparse.Namespace:
    """Parse ``--devices``, ``--repeats``, ``--json`` and the script's own options
    (``add_arguments(parser)``), then split the CPU into ``--devices`` host devices.
    Call it before the first ``import jax``: XLA reads the flag once, at start."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--devices", type=int, default=os.cpu_count() or 1,
                   help="CPU host devices to shard over (default: one per core)")
    p.add_argument("--json", action="store_true")
    add_arguments(p)
    a = p.parse_args()
    if "XLA_FLAGS" not in os.environ:
        os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={a.devices}"
    return a


def shard(tree):
    """``tree`` (canonicalised) with its leading axis split over every local device."""
    import jax
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    from ehss_jax.closed_loop import canonical

    mesh = Mesh(np.array(jax.devices()), ("batch",))
    return jax.device_put(canonical(tree), NamedSharding(mesh, PartitionSpec("batch")))
