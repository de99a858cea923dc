"""A process's memory mappings against Linux's limit on them.

On the CPU backend each compiled program holds about 165-190 memory mappings (measured: 8
structures took the process from 435 to 1759 mappings, a sweep of 40 structures from 437 to
8122; ``jax.clear_caches()`` gives them back). A process that compiles about 340 programs
passes Linux's default limit of 65530 (``vm.max_map_count``), and XLA's compiler fails with
"LLVM compilation error: Cannot allocate memory", then segfaults: a sweep over ``sim.delay`` =
0..99 with four laws (400 structures) did, at its 379th. The sweep, and everything run through
it (bench, margins), frees the compiled programs between structures once the process is
crowded; :func:`~ehss_jax.closed_loop.simulate` and ``simulate_batch`` called in a loop of
one's own (a notebook over many structures) look every :data:`CHECK_EVERY` new programs."""

from __future__ import annotations


def mappings() -> int:
    """The memory mappings this process holds (``/proc/self/maps``); 0 where that file is
    absent (not Linux, where no such limit applies)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def map_limit() -> int:
    """Linux's limit on one process's mappings (``vm.max_map_count``), 65530 by default."""
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 65530


# Rollout programs compiled since the last free; the API looks at the mappings every
# CHECK_EVERY of them (16 programs hold about 2 700 mappings), as reading /proc/self/maps
# costs up to 30 ms in a crowded process.
CHECK_EVERY = 16
_compiled = [0]


def free_if_crowded(fraction: float = 0.5, pending=None) -> None:
    """Drop every compiled program once the process holds ``fraction`` of the limit. Below
    it the programs stay, so a later caller of the same structure does not compile it again;
    above it the next structure compiles afresh (about a second on a 2-core CPU). ``pending``:
    arrays still being computed, waited for first."""
    if mappings() > fraction * map_limit():
        import jax  # here, not at the top: ``ehss --help`` imports no jax

        if pending is not None:
            jax.block_until_ready(pending)
        jax.clear_caches()
        _compiled[0] = 0


def note_compile() -> None:
    """Count one rollout program compiled (called at trace time)."""
    _compiled[0] += 1


def free_after_compiles(pending=None) -> None:
    """After :data:`CHECK_EVERY` programs compiled since the last look, free them if the
    process holds three quarters of the limit: a safety net under the commands' own freeing at
    one half, which it never preempts within a structure."""
    if _compiled[0] >= CHECK_EVERY:
        _compiled[0] = 0
        free_if_crowded(0.75, pending)
