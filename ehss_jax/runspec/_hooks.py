"""Deterministic interruption points for the kill-and-resume tests: a test names a phase in
the environment and the run stops exactly there, instead of a test guessing with a sleep
(which fails on a loaded machine). Inert unless those variables are set."""

from __future__ import annotations

import os
import time


def test_hook(phase: str, where: str | None = None) -> None:
    """``EHSS_TEST_KILL_AT=<phase>``: SIGKILL this process here. ``EHSS_TEST_HOLD_AT=<phase>``:
    write ``<where>/.held-<phase>`` and wait here until a signal ends the process.

    Phases: ``chunk`` (a sweep chunk was written), ``checkpoint`` (a tuning checkpoint was
    written), ``baseline``, ``held_out`` and ``outputs`` (a tuning run's later phases),
    ``compare_run``, ``front_point`` and ``bench_tuning`` (a ``--compare`` run, a front's point
    or a bench's law tuning was written)."""
    if os.environ.get("EHSS_TEST_KILL_AT") == phase:
        import signal

        os.kill(os.getpid(), signal.SIGKILL)
    if os.environ.get("EHSS_TEST_HOLD_AT") == phase:
        if where is not None:
            with open(os.path.join(where, f".held-{phase}"), "w"):
                pass
        while True:
            time.sleep(3600)
