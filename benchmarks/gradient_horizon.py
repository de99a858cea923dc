"""What the gradient through the rollouts sees: the surrogate's gradient against central
differences of the same objective, per horizon.

At the given gains (a ``gains.toml``; default: the config's initial gains), on the config's
training draws, for each horizon ``H`` (the objective's steady-state windows scaled with it)
it prints the gradient, the
central differences (``Tuner.central_differences``, one-sided at a bound of the box) at
``--fd-step`` of the normalised box (default the config's ``fd_step``), their relative error
``|g - fd| / |fd|`` and their cosine. A cosine near 1 is a gradient a descent can follow;
near 0 or negative, the tangents' growth with the horizon has taken over (Metz et al. 2021).

    python benchmarks/gradient_horizon.py CONFIG.toml [--gains FILE.toml] [--horizons 0.25 0.5 1 2]
        [--fd-step H] [--json]
"""

from __future__ import annotations

import dataclasses
import json
import sys

from _common import parse_args


def _options(p):
    p.add_argument("config")
    p.add_argument("--gains", default=None, help="a gains.toml whose [set] holds the tuned keys (default: init)")
    p.add_argument("--horizons", type=float, nargs="*", default=[0.25, 0.5, 1.0, 2.0])
    p.add_argument("--fd-step", type=float, default=None, help="of the normalised box (default: the config's)")


ARGS = parse_args(__doc__, _options) if __name__ == "__main__" else None

import tomllib  # noqa: E402

import numpy as np  # noqa: E402

from ehss_jax.tune.config import TRAIN, load  # noqa: E402
from ehss_jax.tune.run import Tuner  # noqa: E402


def compare(tu: Tuner, u, horizon: float) -> dict:
    b, real, _ = tu.problem.batch(TRAIN, horizon)
    ev = tu.grad_fn(tu.place(np.asarray(u)), b, real, tu.phis(0))
    g = np.asarray(ev.g, float)
    fd = tu.central_differences(u, horizon, tu.phis(0))
    nf = float(np.linalg.norm(fd))
    return {"grad": g.tolist(), "fd": fd.tolist(), "rel_error": float(np.linalg.norm(g - fd) / nf),
            "cosine": float(g @ fd / (np.linalg.norm(g) * nf)), "snr": float(ev.snr)}


def main(a) -> int:
    cfg = load(a.config)
    if a.fd_step is not None:
        cfg = dataclasses.replace(cfg, fd_step=a.fd_step)
    tu = Tuner(cfg)
    values = [p.init for p in cfg.params]
    if a.gains:
        got = tomllib.load(open(a.gains, "rb")).get("set", {})
        values = [got.get(p.key, p.init) for p in cfg.params]
    u = np.asarray(tu.problem.box.encode(values), float)
    rows = [{"horizon_s": H, **compare(tu, u, H)} for H in a.horizons]
    out = {"config": cfg.name, "gains": dict(zip(cfg.keys, values)), "fd_step": cfg.fd_step, "rows": rows}
    if a.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"{cfg.name} at {out['gains']}")
        print("horizon [s]  rel. error  cosine  gradient / central differences")
        for r in rows:
            print(f"{r['horizon_s']:10.3g}  {r['rel_error']:10.3g}  {r['cosine']:6.2f}  "
                  f"{np.round(r['grad'], 5)} / {np.round(r['fd'], 5)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(ARGS))
