"""A process's memory mappings against Linux's limit on them, for the test process and
``fuzz_cli.py``, which compile many programs in one process.

Each compiled program holds about 165 mappings on the CPU backend (measured: 8 structures took
435 -> 1759 mappings of the process, ``jax.clear_caches()`` gave them back). The whole suite in
one process passed the default limit of 65530 (``vm.max_map_count``): XLA's compiler segfaulted
at 93 %, and 1500 fuzz examples in one process ended in "LLVM compilation error: Cannot
allocate memory" and a segfault."""

import jax


def mappings() -> int:
    """The memory mappings this process holds (``/proc/self/maps``)."""
    try:
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)
    except OSError:  # not Linux: report it crowded, so callers free
        return 1 << 30


def map_limit() -> int:
    """Linux's limit on one process's mappings (``vm.max_map_count``)."""
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 65530


def free_if_crowded() -> None:
    """Drop every compiled program once the process holds a third of the limit; below it
    the programs stay, so a later caller of the same structure does not compile it again."""
    if mappings() > map_limit() // 3:
        jax.clear_caches()
