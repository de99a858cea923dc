"""A longer hunt than the property tests: random flags and values on every command, through
``main()``. Every call must exit 0, or 2 with one line on stderr and no traceback.

    python tests/fuzz_cli.py 600        # examples; runs in a scratch folder, prints the failures

A resume command first corrupts one field of one of its folder's resumable files (restored
after). Not collected by pytest (a valid draw may run a real dry-run calibration, which is slow)."""

import contextlib
import io
import os
import shutil
import sys
import tempfile

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehss_jax._memory import free_if_crowded
from ehss_jax.cli import main

FLAGS = ["--set", "--set-file", "--json", "--plot", "--save-trajectory", "--out", "--resume", "--devices",
         "--chunk-size", "--format", "--dry-run", "--merge", "--gains", "--coordinator", "--num-processes",
         "--process-id", "--no-progress", "--hardware"]
SWITCHES = ("--json", "--dry-run", "--no-progress")
COMMANDS = ["sweep a\x00.toml", "tune a\x00b", "bench \x00", "simulate fig4.10", "show fig4.10", "list", "claims",
            "show", "simulate nope", "sweep sweeps/default.toml", "tune sweeps/tune-bs-tv.toml",
            "bench sweeps/bench-smc-vs-backstepping.toml", "tune tiny-tune.toml", "bench tiny-bench.toml",
            "tune --resume tuned", "bench --resume benched", "tune tiny-tune.toml --resume tuned",
            "tune --resume compared --compare", "tune --resume compared", "tune --resume tuned --compare",
            "tune mutated-tune.toml", "bench mutated-bench.toml", "tune mutated-hw-tune.toml",
            "sweep mutated-hw-sweep.toml", "simulate fig4.16-smc --hardware typical"]
# Small configs, so that a valid draw's dry run is quick; "mutated" ones get a random value in
# one of their numeric fields per example.
TINY_TUNE = """scenario = "fig4.10"
n_train = 2
n_test = 2
[set]
"sim.ts" = 1e-3
"sim.t_final" = 0.02
[sample."plant.dkl"]
dist = "normal"
mean = 0.0
std = 1000.0
low = -2000.0
high = 2000.0
[tune]
method = "gradient"
steps = 2
[tune.params."controller.lam_max"]
low = 5.0
high = 50.0
[[tune.objective]]
metric = "rms_error"
weight = 1.0
"""
TINY_BENCH = """controllers = ["bs_tv", "smc"]
n_samples = 2
[[condition]]
name = "c"
scenario = "fig4.16-tv"
[condition.set]
"sim.ts" = 1e-3
"sim.t_final" = 0.02
[condition.sample."plant.dkl"]
dist = "uniform"
low = -2500.0
high = 2500.0
"""
# The hardware in the loop: a profile, its keys drawn and fixed (issue 33).
TINY_HW_TUNE = TINY_TUNE.replace('scenario = "fig4.10"', 'scenario = "fig4.10"\nhardware = "typical"').replace(
    '"sim.t_final" = 0.02', '"sim.t_final" = 0.02\n"sim.delay" = 2\n"sensor.velocity_cutoff" = 300.0').replace(
    "[tune]", '[sample."plant.valve_bandwidth"]\ndist = "uniform"\nlow = 80.0\nhigh = 300.0\n[tune]')
TINY_HW_SWEEP = """scenario = "fig4.16-smc"
controllers = ["smc"]
n_samples = 2
[set]
"sim.ts" = 1e-3
"sim.t_final" = 0.02
"plant.valve_damping" = 0.7
[grid]
hardware = ["ideal", "typical"]
"sim.delay" = [0, 1]
[sample."sensor.pressure_noise_std"]
dist = "uniform"
low = 0.0
high = 40000.0
"""
NUMBERS = st.sampled_from(["0", "-1", "1e308", "1e400", "nan", "inf", "-inf", "1.5", "2", "1e-300", "100000000",
                           "\"x\"", "[1]", "true", "-0.0", "3"])
VALUES = st.one_of(st.text(max_size=20), st.sampled_from([
    "plant.dkl=1e400", "sim.ts=0", "controller.kind=x", "/proc/x", "1e9", "-1", "0", "nan", "inf", "a=b=c",
    "sim.t_final=-1", "plant.mt=nan", "reference.frequency=1e9", "/dev/null", "", "x:y", "localhost:99999",
    "sim.substeps=0", "disturbance.seed=-1", "a\x00b", "a\x00.toml", "x\x00.png", "p.npz\x00", "sweeps",
    "sweeps/default.toml", "typical", "ideal", "plant.valve_model=x", "plant.valve_model=first_order",
    "sim.delay=1.5", "sim.delay=101", "sim.delay=-1", "plant.valve_bandwidth=0", "plant.valve_bandwidth=nan",
    "plant.valve_damping=-1", "sensor.velocity=x", "sensor.position_resolution=-1", "sensor.velocity_cutoff=inf",
    "sensor.pressure_noise_std=-1", "hardware=typical"]))


def corrupt_one(folder: str, where: int, which: int):
    """Replace one field of one resumable JSON file of ``folder`` (as the property tests of
    tests/test_resume_files.py do); returns ``(path, original text)`` to restore, or None."""
    import json

    from test_resume_files import CORRUPT, fields, replaced

    if not os.path.isdir(folder):  # a NUL in it too: the CLI's refusal is what runs
        return None
    files = sorted(os.path.join(r, f) for r, _, fs in os.walk(folder) for f in fs
                   if f.endswith(".json") and os.path.basename(r) in ("compare-runs", "points", "tuning"))
    if not files:
        return None
    path = files[which % len(files)]
    with open(path) as f:
        good = f.read()
    value = json.loads(good)
    paths = list(fields(value))
    with open(path, "w") as f:
        f.write(json.dumps(replaced(value, paths[where % len(paths)], CORRUPT[where % len(CORRUPT)])))
    return path, good


def run(n: int) -> list:
    bad = []

    @settings(max_examples=n, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    @given(st.sampled_from(COMMANDS), st.lists(st.tuples(st.sampled_from(FLAGS), VALUES), max_size=3),
           st.integers(0, 10_000), NUMBERS)
    def one(cmd, flag_values, where, number):
        for name, text in (("mutated-tune.toml", TINY_TUNE), ("mutated-bench.toml", TINY_BENCH),
                           ("mutated-hw-tune.toml", TINY_HW_TUNE), ("mutated-hw-sweep.toml", TINY_HW_SWEEP)):
            lines = text.splitlines()
            numeric = [i for i, line in enumerate(lines) if " = " in line and line.split(" = ")[1][:1] in "-0123456789"]
            i = numeric[where % len(numeric)]
            lines[i] = lines[i].split(" = ")[0] + " = " + number
            with open(name, "w") as f:
                f.write("\n".join(lines) + "\n")
        args = cmd.split(" ")
        for f, v in flag_values:
            args += [f] if f in SWITCHES else [f, v]
        if args[0] in ("sweep", "tune", "bench", "claims") and "--dry-run" not in args:
            args.append("--dry-run")  # refusals are the point; never minutes of compute
        if args[0] == "simulate":
            args += ["--set", "sim.t_final=0.01"]
        restore = corrupt_one(args[args.index("--resume") + 1], where, len(flag_values)) \
            if "--resume" in args[:3] else None
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                rc = main(args)
        except SystemExit as e:
            rc = e.code
        except BaseException as e:  # noqa: BLE001 -- any escape is what we hunt
            bad.append((args, f"raised {e!r}"[:300]))
            return
        finally:
            if restore is not None:
                with open(restore[0], "w") as f:
                    f.write(restore[1])
            free_if_crowded(1 / 3)
        text = err.getvalue().strip()
        if rc == 2 and (len(text.splitlines()) != 1 or "Traceback" in text):
            bad.append((args, f"not one line: {text[:300]}"))
        elif rc not in (0, 2):
            bad.append((args, f"exit {rc}: {text[:300]}"))

    one()
    return bad


if __name__ == "__main__":
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with tempfile.TemporaryDirectory() as d:
        # XLA's persistent cache: a valid draw's dry run compiles the same tiny programs as the
        # last one did, and reads them back instead (jax reads these before its first import).
        os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(d, "xla-cache"))
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
        shutil.copytree(os.path.join(root, "sweeps"), os.path.join(d, "sweeps"))
        os.chdir(d)
        for name, text in (("tiny-tune.toml", TINY_TUNE), ("tiny-bench.toml", TINY_BENCH)):
            with open(name, "w") as f:
                f.write(text)
        # Folders to resume: a tuning run killed at its first checkpoint and a finished bench.
        env = dict(os.environ, EHSS_TEST_KILL_AT="checkpoint")
        import subprocess

        subprocess.run([sys.executable, "-m", "ehss_jax.cli", "tune", "tiny-tune.toml", "--out", "tuned",
                        "--no-progress"], env=env, capture_output=True)
        subprocess.run([sys.executable, "-m", "ehss_jax.cli", "bench", "tiny-bench.toml", "--out", "benched",
                        "--no-progress"], capture_output=True)
        # A finished --compare, whose compare-runs/*.json the resume commands corrupt one field at a time.
        with open("compare-tune.toml", "w") as f:
            f.write(TINY_TUNE.replace("steps = 2", "budget = 60"))
        subprocess.run([sys.executable, "-m", "ehss_jax.cli", "tune", "compare-tune.toml", "--compare", "--out",
                        "compared", "--no-progress"], capture_output=True)
        failures = run(int(sys.argv[1]) if len(sys.argv) > 1 else 300)
    for args, why in failures:
        print(args, why)
    print(f"{len(failures)} failures")
    sys.exit(1 if failures else 0)
