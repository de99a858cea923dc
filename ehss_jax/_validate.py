"""The validation layer every entry point shares: the CLI, the sweep, tune and bench
configs, and the Python ``build`` API. Types, integers, ranges, paths, sizes and
contradictions are checked before any compile or compute; each refusal is one
:class:`~ehss_jax.errors.ConfigError` line naming what is wrong and what is allowed.
"""

from __future__ import annotations

import math
import os
import stat

from .errors import ConfigError

# Size limits: what a 2-core laptop or one accelerator can plan, compile and hold. A
# chunk's memory is about CHUNK_BYTES_PER_ROLLOUT per rollout (the block's samples and
# the solver stages, float64), so MAX_CHUNK keeps a chunk near 200 MB.
MAX_SAMPLES = 10_000_000
MAX_GRID_POINTS = 100_000
MAX_ROLLOUTS = 100_000_000
MAX_CHUNK = 65_536
CHUNK_BYTES_PER_ROLLOUT = 3_000
MAX_SEED = 2**32 - 1
MAX_NAME = 100
# ``atomic_write`` names its temporary ``.tmp-XXXXXXXX<name>``: 13 more characters, and
# file systems allow 255 in a name.
MAX_FILE_NAME = 255 - 13
# A TOML input (a config, a set file) is a regular file of at most this many bytes: never a
# device (/dev/zero reads without end) or a folder.
MAX_TOML_BYTES = 10_000_000
_SYSTEM = ("/proc", "/sys", "/dev")


def _no_nul(path: str, flag: str) -> None:
    # The OS cannot name a file with a NUL byte; Python raises ValueError, not OSError.
    if "\x00" in path:
        raise ConfigError(f"{flag} {path!r}: holds a NUL byte; allowed: a file system path")


def read_toml(path: str, label: str = "") -> tuple[dict, str]:
    """``(table, text)`` of a TOML file; unreadable or invalid is one line (``label`` is
    the flag it came from, e.g. ``"--set-file "``)."""
    import tomllib

    _no_nul(path, label.strip() or "config")
    try:
        with open(path, "rb") as f:
            st = os.fstat(f.fileno())
            if not stat.S_ISREG(st.st_mode):
                raise ConfigError(f"{label}{path}: not a regular file; allowed: a TOML file")
            data = f.read(MAX_TOML_BYTES + 1)
        if len(data) > MAX_TOML_BYTES:
            raise ConfigError(f"{label}{path}: larger than {MAX_TOML_BYTES // 1_000_000} MB; allowed: a TOML file of at "
                         f"most {MAX_TOML_BYTES // 1_000_000} MB")
        text = data.decode()
        return tomllib.loads(text), text
    except OSError as e:
        raise ConfigError(f"{label}{path}: cannot read ({e.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{label}{path}: not valid TOML ({str(e).splitlines()[0]})") from None


def read_set_file(path: str) -> dict:
    """The ``[set]`` table of a TOML file (a tuner's ``gains.toml``), values unparsed.

    Other tables (``[tuned]``: where the gains came from) are informational."""
    raw, _ = read_toml(path, "--set-file ")
    table = raw.get("set")
    if not isinstance(table, dict) or not table:
        raise ConfigError(f"--set-file {path}: no [set] table of KEY = VALUE; allowed: a file such as an "
                          "'ehss tune' run's gains.toml")
    for key, value in table.items():
        if isinstance(value, (dict, list)):
            raise ConfigError(f"--set-file {path}: set.{key} is a {type(value).__name__}; allowed: a number or a name")
    return dict(table)


def laws(key: str, v, known) -> list:
    """A non-empty list of distinct law names."""
    if not isinstance(v, list) or not v or not all(isinstance(c, str) for c in v):
        raise ConfigError(f"{key}: expected a non-empty list of names; allowed: {', '.join(known)}")
    for c in v:
        if c not in known:
            raise ConfigError(f"{key}: {c!r} is unknown; allowed: {', '.join(known)}")
    if len(set(v)) != len(v):
        raise ConfigError(f"{key}: a controller is listed twice")
    return v


def integer(key: str, v, low: int | None = None, high: int | None = None) -> int:
    """An integral value (``3`` or ``3.0``, never ``1.5``, ``true`` or ``"3"``) within bounds."""
    rng = f"an integer{'' if low is None else f' >= {low}'}{'' if high is None else f' <= {high}'}"
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (isinstance(v, float) and not v.is_integer()):
        raise ConfigError(f"{key}: {v!r}; allowed: {rng}")
    try:
        i = int(v)
    except (OverflowError, ValueError):
        raise ConfigError(f"{key}: {v!r}; allowed: {rng}") from None
    if (low is not None and i < low) or (high is not None and i > high):
        raise ConfigError(f"{key}: {v!r}; allowed: {rng}")
    return i


def seed(key: str, v) -> int:
    """A PRNG seed: an integer in [0, 2^32 - 1] (beyond it seeds would alias)."""
    return integer(key, v, 0, MAX_SEED)


def name(key: str, v) -> str:
    """A run name, used in folder names: letters, digits and ``- _ . +``, no path."""
    if not isinstance(v, str) or not v or len(v) > MAX_NAME or v in (".", "..") or \
            not all(ch.isalnum() or ch in "-_.+" for ch in v):
        raise ConfigError(f"{key}: {v!r}; allowed: a name of 1-{MAX_NAME} letters, digits, '-', '_', '.', '+' "
                     "(no path separators)")
    return v


def table(key: str, v) -> dict:
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise ConfigError(f"{key}: a {type(v).__name__}; allowed: a table")
    return v


def str_list(key: str, v, allowed=None) -> list:
    if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
        raise ConfigError(f"{key}: {v!r}; allowed: a non-empty list of names" +
                     (f" from {', '.join(allowed)}" if allowed else ""))
    return v


def _writable_ancestor(path: str, flag: str) -> None:
    """The nearest existing ancestor must be a folder we may write into."""
    d = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(d):
        parent = os.path.dirname(d)
        if parent == d:
            break
        d = parent
    if not os.path.isdir(d):
        raise ConfigError(f"{flag} {path!r}: {d} is a file, not a folder")
    if not os.access(d, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} {path!r}: {d} is not writable")


def _not_system(path: str, flag: str) -> None:
    real = os.path.realpath(path)
    if any(real == s or real.startswith(s + os.sep) for s in _SYSTEM):
        raise ConfigError(f"{flag} {path!r}: resolves into a system folder ({real}); allowed: a path in an "
                     "ordinary folder")


def out_file(path: str | None, suffixes: tuple, flag: str) -> None:
    """An output file: the right suffix, a legal name, not a folder, in a writable place."""
    if path is None:
        return
    if not isinstance(path, str) or not path.strip():
        raise ConfigError(f"{flag}: an empty path; allowed: a file name ending in {' or '.join(suffixes)}")
    _no_nul(path, flag)
    if not path.lower().endswith(suffixes):
        raise ConfigError(f"{flag} {path!r}: the file name must end in {' or '.join(suffixes)}")
    if len(os.path.basename(path)) > MAX_FILE_NAME:
        raise ConfigError(f"{flag}: the file name has {len(os.path.basename(path))} characters; allowed: at most "
                     f"{MAX_FILE_NAME}")
    if os.path.isdir(path):
        raise ConfigError(f"{flag} {path!r}: is a folder; allowed: a file name")
    _not_system(path, flag)
    _writable_ancestor(path, flag)
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise ConfigError(f"{flag} {path!r}: exists and is not writable")


def out_dir(path: str | None, flag: str) -> None:
    """An output folder: not empty, not a file, a legal name, in a writable place."""
    if path is None:
        return
    if not isinstance(path, str) or not path.strip():
        raise ConfigError(f"{flag}: an empty path; allowed: a folder name")
    _no_nul(path, flag)
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError(f"{flag} {path!r}: is a file; allowed: a folder")
    if len(os.path.basename(os.path.normpath(path))) > MAX_FILE_NAME:
        raise ConfigError(f"{flag}: the folder name is too long; allowed: at most {MAX_FILE_NAME} characters")
    _not_system(path, flag)
    if os.path.isdir(path):
        if not os.access(path, os.W_OK | os.X_OK):
            raise ConfigError(f"{flag} {path!r}: is not writable")
    else:
        _writable_ancestor(os.path.join(path, "x"), flag)


def coordinator(v: str | None) -> None:
    """``HOST:PORT`` with a port in 1-65535."""
    if v is None:
        return
    host, sep, port = v.rpartition(":")
    ok = bool(sep and host and port.isdigit() and 1 <= int(port) <= 65535)
    if not ok:
        raise ConfigError(f"--coordinator {v!r}; allowed: HOST:PORT, e.g. 10.0.0.1:1234 (port 1-65535)")


def sizes(n_samples: int, grid_points: int, rollouts: int, chunk: int, flag_chunk: str = "chunk_size") -> None:
    """Refuse a plan that cannot fit, with the estimate."""
    if n_samples > MAX_SAMPLES:
        raise ConfigError(f"n_samples: {n_samples}; allowed: at most {MAX_SAMPLES:.0e} draws per grid point")
    if grid_points > MAX_GRID_POINTS:
        raise ConfigError(f"grid: {grid_points} points; allowed: at most {MAX_GRID_POINTS:.0e}")
    if rollouts > MAX_ROLLOUTS:
        raise ConfigError(f"the plan has {rollouts:.3g} rollouts; allowed: at most {MAX_ROLLOUTS:.0e} per run "
                     "(split it into several sweeps)")
    if chunk > MAX_CHUNK:
        gb = chunk * CHUNK_BYTES_PER_ROLLOUT / 1e9
        raise ConfigError(f"{flag_chunk}: {chunk} rollouts, about {gb:.3g} GB per chunk; allowed: at most {MAX_CHUNK}")


def finite(key: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{key}: {v!r} is not a number")
    try:
        f = float(v)
    except OverflowError:
        raise ConfigError(f"{key}: {v!r} is too large; allowed: a finite number") from None
    if not math.isfinite(f):
        raise ConfigError(f"{key}: {v!r}; allowed: a finite number")
    return f

