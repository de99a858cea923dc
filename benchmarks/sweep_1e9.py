"""The 1e9 rollout-step sweep: 10,000 rollouts of the time-varying law on the 5 Hz
sine at Ts = 1e-4 over 10 s (1e5 periods each), through ``ehss sweep``, timed
end to end (wall time, process start and compile included), beside the independent
yardstick (``../shared/bench/yardstick.py``) run in the same run: ``wall_over_yardstick`` is
the sweep's wall time over ``rollout_steps / yardstick rate``.

    python benchmarks/sweep_1e9.py [--rollouts 10000] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from _common import YARDSTICK

CONFIG = """
name = "bench-1e9"
scenario = "fig4.10"
controllers = ["bs_tv"]
n_samples = {n}
seed = 0
chunk_size = {chunk}

[set]
"sim.ts" = 1e-4
"sim.t_final" = {t_final}

[sample."plant.dkl"]
dist = "uniform"
low = -2500.0
high = 2500.0

[sample."disturbance.amplitude"]
dist = "uniform"
low = 0.0
high = 0.1
"""


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--rollouts", type=int, default=10_000)
    p.add_argument("--t-final", type=float, default=10.0)
    p.add_argument("--chunk-size", type=int, default=1000)
    p.add_argument("--json", action="store_true")
    p.add_argument("--yardstick", default=YARDSTICK)
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as d:
        cfg = os.path.join(d, "bench.toml")
        with open(cfg, "w") as f:
            f.write(CONFIG.format(n=a.rollouts, chunk=a.chunk_size, t_final=a.t_final))
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "ehss_jax.cli", "sweep", cfg, "--out", os.path.join(d, "out"),
                        "--no-progress"], check=True)
        wall = time.perf_counter() - t0
    steps = a.rollouts * round(a.t_final / 1e-4)
    y = subprocess.run([sys.executable, a.yardstick, "--json"], check=True, capture_output=True, text=True)
    yard = json.loads(y.stdout.strip().splitlines()[-1])["yardstick_rollout_steps_per_s"]
    out = {"rollouts": a.rollouts, "rollout_steps": steps, "wall_s": wall,
           "sweep_rollout_steps_per_s": steps / wall, "yardstick_rollout_steps_per_s": yard,
           "yardstick_s": steps / yard, "wall_over_yardstick": wall / (steps / yard)}
    print(json.dumps(out) if a.json else "\n".join(f"{k:30s} {v}" for k, v in out.items()))


if __name__ == "__main__":
    main()
