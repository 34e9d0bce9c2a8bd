"""The shared key of a deployment: from --key-file, $WIREMOTE_KEY_FILE or $WIREMOTE_KEY.

The one module of the wire layer that reads a file or the environment; the shells call it at start.
"""

from __future__ import annotations

from collections.abc import Mapping

from netem.traces import InputFileError, one_line, read_bounded_bytes
from wiremote.wire.codec import INSECURE_KEY, MIN_KEY_BYTES

__all__ = ["KeyMissing", "load_key"]

# The largest key file read: a key is a line of text (`secrets.token_hex(32)` is 64 bytes).
MAX_KEY_FILE_BYTES = 4096


def load_key(key_file: str | None, environ: Mapping[str, str], insecure: bool) -> bytes:
    """The shared key: --key-file, else $WIREMOTE_KEY_FILE, else $WIREMOTE_KEY; raises KeyMissing."""
    path = key_file or environ.get("WIREMOTE_KEY_FILE")
    if path:
        # A regular file, bounded and non-blocking (a FIFO or /dev/zero is refused); an empty
        # one is an error, never an unauthenticated or random key.
        try:
            key = read_bounded_bytes(path, MAX_KEY_FILE_BYTES).strip()
        except InputFileError as e:
            raise KeyMissing(f"key file: {e}") from None
        if not key:
            raise KeyMissing(f"key file {path} holds only whitespace, expected a key")
    elif environ.get("WIREMOTE_KEY"):
        key = environ["WIREMOTE_KEY"].strip().encode()
    elif insecure:
        return INSECURE_KEY
    else:
        raise KeyMissing(
            "no key: give --key-file FILE, or set WIREMOTE_KEY_FILE or WIREMOTE_KEY "
            "(the same secret on every node), or pass --insecure to run unauthenticated"
        )
    if len(key) < MIN_KEY_BYTES:
        raise KeyMissing(
            f"key too short ({len(key)} bytes); use at least {MIN_KEY_BYTES}, e.g. 32 random hex bytes"
        )
    return key


class KeyMissing(Exception):
    """A service cannot start: no usable key (and not --insecure); its message is one line."""

    def __init__(self, message: str) -> None:
        super().__init__(one_line(message))
