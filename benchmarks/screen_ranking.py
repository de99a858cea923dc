"""How well a screen on the first few training draws ranks the explored starts
(``[tune] screen``, successive halving): per config and seed, the starts of
``ehss_jax.tune.methods.start_points`` on every training draw and on the first ``m`` of them.

For each ``m`` it reports the rank, in the screen's order, of the start that is best on every
draw (0: the screen picked it too), and whether it is among the ``ceil(starts m / n_train)``
points the screen promotes to the full evaluation (then the descent starts where it would
without the screen). The seeds are the ones ``ehss tune --compare`` runs (the config's and the
next two).

    python benchmarks/screen_ranking.py [CONFIG.toml ...] [--screens 4 8 16] [--json]
"""

from __future__ import annotations

import json
import math
import os
import sys

from _common import CRITERION_CONFIGS as DEFAULT
from _common import SWEEPS, parse_args


def _options(p):
    p.add_argument("configs", nargs="*", default=[os.path.join(SWEEPS, c) for c in DEFAULT])
    p.add_argument("--screens", type=int, nargs="+", default=[4, 8, 16])


ARGS = parse_args(__doc__, _options) if __name__ == "__main__" else None

import numpy as np  # noqa: E402

from ehss_jax.errors import ConfigError  # noqa: E402
from ehss_jax.tune.compare import SEEDS  # noqa: E402
from ehss_jax.tune.config import load  # noqa: E402
from ehss_jax.tune.methods import start_points  # noqa: E402
from ehss_jax.tune.run import Tuner  # noqa: E402


def _order(J) -> list:
    return [int(i) for i in np.argsort(np.where(np.isfinite(J), J, np.inf), kind="stable")]


def main(a) -> int:
    try:
        cfgs = [load(p) for p in a.configs]
        bad = [(c.name, m) for c in cfgs for m in a.screens if not 0 < m < c.n_train]
        if bad or any(not c.starts for c in cfgs):
            raise ConfigError(f"{bad[0][0]}: --screens {bad[0][1]}; allowed: 1 to n_train - 1" if bad else
                              "a config without [tune] starts; allowed: configs with starts >= 1")
    except ConfigError as e:
        print(f"screen_ranking: {e}", file=sys.stderr)
        return 2
    rows = []
    for cfg in cfgs:
        t = Tuner(cfg)
        for s in range(SEEDS):
            us = np.asarray(start_points(t.u0, cfg.starts, cfg.seed + s)[1:])
            full = _order(t.deployed(us))
            row = {"config": cfg.name, "seed": cfg.seed + s, "starts": cfg.starts, "n_train": cfg.n_train,
                   "screens": {}}
            for m in a.screens:
                order = _order(t.deployed(us, m))
                k = math.ceil(cfg.starts * m / cfg.n_train)
                rank = order.index(full[0])
                row["screens"][m] = {"rank_of_best": rank, "promoted": k, "best_promoted": rank < k}
            rows.append(row)
            if not a.json:
                print(f"{cfg.name} seed {cfg.seed + s}: " + ", ".join(
                    f"m={m}: rank {v['rank_of_best']} (top {v['promoted']} promoted)" for m, v in row["screens"].items()),
                    file=sys.stderr)
    summary = {str(m): sum(r["screens"][m]["best_promoted"] for r in rows) for m in a.screens}
    print(json.dumps({"rows": rows, "best_promoted_count": summary, "cases": len(rows)}, indent=1 if a.json else None))
    return 0


if __name__ == "__main__":
    sys.exit(main(ARGS))
