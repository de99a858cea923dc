"""Wall time of ``ehss --help`` and ``ehss list`` in a fresh process (target: under 0.5 s).

The command line builds every parser without importing jax (the package's names load on
first use); this measures it, median of ``--repeats`` fresh interpreters."""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    out = {}
    for label, argv in (("help", ["--help"]), ("list", ["list"])):
        times = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "ehss_jax.cli", *argv], check=True, capture_output=True)
            times.append(time.perf_counter() - t0)
        out[f"{label}_s"] = statistics.median(times)
    out["target_s"] = 0.5
    out["met"] = all(v < 0.5 for k, v in out.items() if k.endswith("_s") and k != "target_s")
    print(json.dumps(out) if a.json else "\n".join(f"{k}: {v}" for k, v in out.items()))


if __name__ == "__main__":
    main()
