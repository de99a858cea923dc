"""The error every refusal of user input raises, and the escaping that keeps it one line."""

from __future__ import annotations


def one_line(text: str) -> str:
    """`text` with control characters escaped, so that it prints as one line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class ConfigError(ValueError):
    """Bad user input: a one-line message naming the key and what is allowed.

    The message often quotes what the user wrote (a TOML key, a flag value), which may hold a
    newline or another control character; those are escaped so that the refusal stays one line.
    """

    def __init__(self, message="", *args):
        super().__init__(one_line(str(message)), *args)
