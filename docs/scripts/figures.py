"""Regenerate the figures the docs show, each from the command that makes it.

    python docs/scripts/figures.py                 # every figure (about 40 minutes on 2 cores)
    python docs/scripts/figures.py default-tradeoff.png hardware-typical-fig4.10.png

Each figure is a plot that an ``ehss`` command (or a ``benchmarks/`` script) writes into its
run folder (or, for ``simulate --plot``, straight to a file); this script runs the command into ``runs/docs-*``
and copies the plot to ``docs/``. ``tests/test_docs.py`` checks that every image a page shows
is listed here and committed.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
RUNS = os.path.join("runs", "docs")

# docs figure -> (the command, the plot it writes: a path under the run folder, or None when
# the command writes the figure itself)
FIGURES = {
    "default-map-disturbance.kind.png": (f"ehss sweep sweeps/default.toml --out {RUNS}-default",
                                         "plots/map_disturbance.kind.png"),
    "default-tradeoff.png": (f"ehss sweep sweeps/default.toml --out {RUNS}-default", "plots/tradeoff.png"),
    "hardware-typical-fig4.10.png": ("ehss simulate fig4.10 --hardware typical --set sim.ts=1e-4 "
                                     "--set sim.t_final=0.5 --plot docs/hardware-typical-fig4.10.png", None),
    "compare-bs-tv-smooth.png": (f"ehss tune sweeps/tune-bs-tv-smooth.toml --compare --out {RUNS}-compare-bs-tv-smooth",
                                 "plots/compare.png"),
    "tune-bs-tv-smooth-convergence.png": (f"ehss tune sweeps/tune-bs-tv-smooth.toml --out {RUNS}-tune-bs-tv-smooth",
                                          "plots/convergence.png"),
    "bench-profile.png": (f"ehss bench sweeps/bench-smc-vs-backstepping.toml --out {RUNS}-bench", "plots/profile.png"),
    "bench-fronts-dist-constant.png": (f"ehss bench sweeps/bench-smc-vs-backstepping.toml --out {RUNS}-bench",
                                       "plots/fronts_dist-constant.png"),
    "bench-fronts-track-17hz.png": (f"ehss bench sweeps/bench-smc-vs-backstepping.toml --out {RUNS}-bench",
                                    "plots/fronts_track-17hz.png"),
    "hardware-margin-bandwidth.png": (f"ehss bench sweeps/bench-hardware.toml --out {RUNS}-bench-hardware",
                                      "plots/margin_typical_plant.valve_bandwidth.png"),
    "tune-suite-ecdf.png": (f"python benchmarks/tune_suite.py --seed 4099 --n 24 --jobs 2 --out {RUNS}-tune-suite",
                            "plots/ecdf.png"),
    "tune-suite-hw-ecdf.png": (f"python benchmarks/tune_suite.py --seed 8117 --n 24 --jobs 2 --hardware "
                               f"--out {RUNS}-tune-suite-hw", "plots/ecdf.png"),
    "observer-noise-bandwidth-heatmap.png": (f"ehss sweep sweeps/observer-noise-bandwidth.toml --out {RUNS}-observer",
                                             "plots/heatmap.png"),
}


def out_dir(command: str) -> str | None:
    words = command.split()
    return words[words.index("--out") + 1] if "--out" in words else None


def main(names: list[str]) -> int:
    os.chdir(ROOT)
    todo = names or list(FIGURES)
    unknown = [n for n in todo if n not in FIGURES]
    if unknown:
        print(f"unknown figure {unknown[0]!r}; allowed: {', '.join(FIGURES)}", file=sys.stderr)
        return 2
    done = set()
    for name in todo:
        command, plot = FIGURES[name]
        out = out_dir(command)
        if command not in done:
            if out and os.path.isdir(out):
                shutil.rmtree(out)
            print(f"$ {command}", flush=True)
            subprocess.run(command.split(), check=True)
            done.add(command)
        if plot is not None:
            shutil.copyfile(os.path.join(out, plot), os.path.join("docs", name))
        print(f"docs/{name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
