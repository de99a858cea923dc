import os
import shutil
import tempfile

import pytest

# Two host devices so the sharded paths run in CI as they do on a multi-core box.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
# Two test workers (pytest-xdist's -n 2) on one GPU: each takes memory as it needs it, instead
# of both asking for 75 % of it at start.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

# One persistent compilation cache for the session and every process its tests start: a CLI
# run in a subprocess (killed and resumed, two processes, a dry run then the run) otherwise
# compiles again what the test process or the run before it compiled (measured on the 2-core
# CPU: the tune resume test 136 -> 86 s). A fresh folder each session, so a session still
# compiles each program once, and removed at its end. pytest-xdist's workers inherit the
# variable, so two workers share one cache and the controller removes it. The tool itself
# never sets a cache.
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="ehss-jax-test-cache-")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")

import jax  # noqa: E402
from ehss_jax._memory import free_if_crowded  # noqa: E402

jax.config.update("jax_enable_x64", True)


def pytest_unconfigure(config):
    if _OWN_CACHE:
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


class TraceCounter:
    """Fresh compiled entry points around ``closed_loop.rollout`` that count how often
    it is traced: a value change that retraces shows up as a second trace."""

    def __init__(self):
        import equinox as eqx
        import jax

        from ehss_jax import closed_loop

        self.n = 0

        def roll(s):
            self.n += 1
            return closed_loop.rollout(s)

        self._batch = eqx.filter_jit(jax.vmap(roll))
        self._single = eqx.filter_jit(roll)
        self._canonical = closed_loop.canonical

    def batch(self, scenarios):
        return self._batch(self._canonical(scenarios))

    def single(self, scn):
        return self._single(self._canonical(scn))


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop every compiled program after a test module once the process holds a third of
    Linux's limit on memory mappings (``ehss_jax._memory``): the whole suite in one process
    otherwise passes it and XLA's compiler segfaults."""
    yield
    free_if_crowded(1 / 3)


@pytest.fixture
def trace_counter():
    return TraceCounter()


@pytest.fixture
def refused(capsys):
    """``refused(argv, out, needle)``: the command exits 2 with one line on stderr that names
    ``needle``, no traceback, and writes nothing at ``out``."""
    from ehss_jax.cli import main

    def check(argv, out, needle):
        capsys.readouterr()
        rc = main(list(argv))
        err = capsys.readouterr().err.strip()
        assert rc == 2, (rc, err)
        assert len(err.splitlines()) == 1 and needle in err and "Traceback" not in err, err
        assert not os.path.exists(out)

    return check
