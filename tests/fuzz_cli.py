"""A longer hunt than the property tests: random flags and values on every command, through
``main()``. Every call must exit 0, or 2 with one line on stderr and no traceback.

    python tests/fuzz_cli.py 600        # examples; runs in a scratch folder, prints the failures

Not collected by pytest (a valid draw may run a real dry-run calibration, which is slow)."""

import contextlib
import io
import os
import shutil
import sys
import tempfile

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehss_jax.cli import main

FLAGS = ["--set", "--set-file", "--json", "--plot", "--save-trajectory", "--out", "--resume", "--devices",
         "--chunk-size", "--format", "--dry-run", "--merge", "--gains", "--coordinator", "--num-processes",
         "--process-id", "--no-progress"]
SWITCHES = ("--json", "--dry-run", "--no-progress")
COMMANDS = ["sweep a\x00.toml", "tune a\x00b", "bench \x00", "simulate fig4.10", "show fig4.10", "list", "claims",
            "show", "simulate nope", "sweep sweeps/default.toml", "tune sweeps/tune-bs-tv.toml",
            "bench sweeps/bench-smc-vs-backstepping.toml"]
VALUES = st.one_of(st.text(max_size=20), st.sampled_from([
    "plant.dkl=1e400", "sim.ts=0", "controller.kind=x", "/proc/x", "1e9", "-1", "0", "nan", "inf", "a=b=c",
    "sim.t_final=-1", "plant.mt=nan", "reference.frequency=1e9", "/dev/null", "", "x:y", "localhost:99999",
    "sim.substeps=0", "disturbance.seed=-1", "a\x00b", "a\x00.toml", "x\x00.png", "p.npz\x00", "sweeps",
    "sweeps/default.toml"]))


def run(n: int) -> list:
    bad = []

    @settings(max_examples=n, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    @given(st.sampled_from(COMMANDS), st.lists(st.tuples(st.sampled_from(FLAGS), VALUES), max_size=3))
    def one(cmd, flag_values):
        args = cmd.split(" ")
        for f, v in flag_values:
            args += [f] if f in SWITCHES else [f, v]
        if args[0] in ("sweep", "tune", "bench", "claims") and "--dry-run" not in args:
            args.append("--dry-run")  # refusals are the point; never minutes of compute
        if args[0] == "simulate":
            args += ["--set", "sim.t_final=0.01"]
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                rc = main(args)
        except SystemExit as e:
            rc = e.code
        except BaseException as e:  # noqa: BLE001 -- any escape is what we hunt
            bad.append((args, f"raised {e!r}"[:300]))
            return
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
        shutil.copytree(os.path.join(root, "sweeps"), os.path.join(d, "sweeps"))
        os.chdir(d)
        failures = run(int(sys.argv[1]) if len(sys.argv) > 1 else 300)
    for args, why in failures:
        print(args, why)
    print(f"{len(failures)} failures")
    sys.exit(1 if failures else 0)
