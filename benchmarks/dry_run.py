"""How close ``--dry-run``'s estimate comes to the run it estimates (target: within 30 %).

For each command it runs ``--dry-run`` and then the run itself, each in a fresh process, and
reports the estimate, the run's wall time (process start to end, compiles included) and their
ratio. The default cases are shipped configs: the default sweep, the shipped bench, a tuning
run, a front and a ``--compare`` (the tuning estimate's constants were measured on these), and
two tuning configs that were not (``tune-hw``, ``observer``).

    python benchmarks/dry_run.py [--cases sweep,bench,tune,front,compare] [--json]

About 15 minutes on a 2-core CPU with every case.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

CASES = {
    "sweep": ["sweep", "sweeps/default.toml"],
    "bench": ["bench", "sweeps/bench-smc-vs-backstepping.toml"],
    "tune": ["tune", "sweeps/tune-bs-tv-smooth.toml"],
    "front": ["tune", "sweeps/front-smc.toml"],
    "compare": ["tune", "sweeps/tune-bs-tv.toml", "--compare"],
    # Not used while the tuning estimate's constants were measured: its check on unseen configs.
    "tune-hw": ["tune", "sweeps/tune-smcd-hw.toml"],
    "observer": ["tune", "sweeps/tune-observer-omega.toml"],
}
TARGET = 0.3


def ehss(args: list[str]) -> tuple[float, str]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "ehss_jax.cli", *args], capture_output=True, text=True, check=True)
    return time.perf_counter() - t0, r.stdout


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=",".join(CASES))
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    os.chdir(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    rows = {}
    for name in a.cases.split(","):
        cmd = CASES[name]
        _, out = ehss([*cmd, "--dry-run"])
        plan = json.loads(out)
        est = plan["estimated_s"]
        d = tempfile.mkdtemp(prefix=f"dry-run-{name}-")
        try:
            wall, _ = ehss([*cmd, "--out", os.path.join(d, "run"), "--no-progress"])
            tj = os.path.join(d, "run", "tune.json")
            split = json.load(open(tj)).get("wall_split_s") if os.path.exists(tj) else None
        finally:
            shutil.rmtree(d, ignore_errors=True)
        rows[name] = {"estimated_s": est, "wall_s": wall, "ratio": est / wall, "met": abs(est / wall - 1) <= TARGET,
                      "estimated_parts_s": plan.get("estimated_parts_s"), "run_split_s": split}
        if not a.json:
            print(f"{name:8s} estimated {est:7.1f} s  ran {wall:7.1f} s  ratio {est / wall:.2f}", flush=True)
            for k, v in (("estimate", plan.get("estimated_parts_s")), ("run", split)):
                if v:
                    print(f"         {k}: " + ", ".join(f"{p} {t:.1f}" for p, t in v.items()), flush=True)
    out = {"cases": rows, "target": f"within {TARGET:.0%}", "met": all(r["met"] for r in rows.values())}
    if a.json:
        print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
