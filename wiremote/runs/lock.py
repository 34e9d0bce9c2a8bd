"""One lock for every writer of a run (or sweep) directory, and the rule for what is already there.

Every command that writes a directory (`sim --out`, `run`, `soak`, `collect`, `sweep`, `map`,
`report` when it writes figures) holds `DIR/.run.lock` (flock, exclusive, never waited for) from
before its first write to its last. A second writer is refused with one line and exit status 2
instead of interleaving its files with the first's. flock is released by the kernel when the
process ends, however it ends, so a killed writer leaves no stale lock; the file itself is
removed on release (an acquirer checks that the file it locked is still the one at the path, so
removing it is safe).

A fresh run (`sim`, `run`, `soak`) is refused, status 2, in a directory that already holds a run
unless `force`, which deletes the earlier run's files first. The other writers update what is
there by their own rules (`collect` writes only the files it made, `sweep` and `map` resume,
`report` rewrites its figures).

A directory that cannot be created or written (read-only, full, no such parent, a name too long)
is one line and exit status 1, said before any work is done.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
from pathlib import Path
from typing import Any

from wiremote.runs import layout
from wiremote.topology import NODES

__all__ = [
    "DirectoryLock",
    "DirectoryRefused",
    "RUN_FILE_PATTERNS",
    "add_force_option",
    "clear_run",
    "holds_run",
    "lock_run_directory",
    "shown",
]

EXIT_FAILED = 1
EXIT_USAGE = 2
# What a run leaves in its directory; --force removes these before a new run.
RUN_FILE_PATTERNS = ("*.csv", "*.json", "*.log", "*.toml", "*.token", "*.tmp", "*.mcap", "*.prom")
# The files that say a directory holds a run: any one of them is refused without --force.
_RUN_MARKERS = (
    layout.CONFIG,
    layout.RUN_FACTS,
    layout.RESULT,
    layout.GROUND_TRUTH,
    layout.OLD_GROUND_TRUTH,
    layout.LINKS,
    layout.MCAP,
)
_MAX_SHOWN_CHARS = 120  # of a path in a one-line message (a 5000-character --out stays readable)


class DirectoryRefused(Exception):
    """A directory a command may not write: `line` for stderr, `status` the exit status (2: in use
    or holds a run; 1: cannot be created or written)."""

    def __init__(self, line: str, status: int) -> None:
        super().__init__(line)
        self.line = line
        self.status = status


def shown(path: str | Path) -> str:
    """`path` as one line shows it: shortened in the middle if long, control characters escaped."""
    text = str(path)
    if len(text) > _MAX_SHOWN_CHARS:
        half = _MAX_SHOWN_CHARS // 2
        text = f"{text[:half]}…{text[-half:]} ({len(text)} characters)"
    if not text.isprintable():  # a newline in the name would break the one line
        text = text.encode("unicode_escape", "backslashreplace").decode("ascii")
    return text


def holds_run(directory: Path) -> str | None:
    """The first file that says `directory` holds a run (config, facts, result, ground truth,
    datagrams, run.mcap, a node's log), or None."""
    for name in _RUN_MARKERS:
        if (directory / name).exists():
            return name
    for node in NODES:
        for path in directory.glob(f"{node}.*.csv"):
            return path.name
    return None


def clear_run(directory: Path) -> None:
    """Remove what an earlier run left in `directory` (--force): its logs, facts, incarnations."""
    for pattern in RUN_FILE_PATTERNS:
        for path in directory.glob(pattern):
            if path.is_file():
                path.unlink()
    incarnations = directory / layout.INCARNATIONS
    if incarnations.is_dir():
        shutil.rmtree(incarnations)


class DirectoryLock:
    """A held `.run.lock`; `release()` (or leaving the `with`) removes it, and the directories the
    claim created if nothing was written in them."""

    def __init__(self, directory: Path, fd: int, created: list[Path]) -> None:
        self.directory = directory
        self.fd = fd
        self._created = created  # deepest first

    def release(self) -> None:
        """Unlock: the lock file is removed while still held, then closed (idempotent)."""
        if self.fd < 0:
            return
        with contextlib.suppress(OSError):
            (self.directory / layout.RUN_LOCK).unlink()
        os.close(self.fd)
        self.fd = -1
        _remove_empty(self._created)

    def __enter__(self) -> DirectoryLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _remove_empty(created: list[Path]) -> None:
    """Remove the directories a claim created (deepest first) while they are empty: a refused or
    failed command leaves no empty directory behind."""
    for path in created:
        try:
            path.rmdir()
        except OSError:
            break


def _missing_ancestors(directory: Path) -> list[Path]:
    """`directory` and its ancestors that do not exist yet, deepest first."""
    missing = []
    path = directory.absolute()
    while not os.path.lexists(path) and path != path.parent:
        missing.append(path)
        path = path.parent
    return missing


def _why(e: OSError) -> str:
    return e.strerror or str(e)


def lock_run_directory(
    directory: str | Path, command: str, *, fresh: bool = False, force: bool = False
) -> DirectoryLock:
    """Create `directory` if needed and hold its lock for `wiremote <command>`; DirectoryRefused.

    Refused (2) if another process holds it, or, for a `fresh` run, if it holds a run and not
    `force` (with `force` the earlier run's files are deleted); (1) if it cannot be written."""
    directory = Path(directory)
    prefix = f"wiremote {command}"
    created = _missing_ancestors(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DirectoryRefused(
            f"{prefix}: cannot create {shown(directory)}: {_why(e)}", EXIT_FAILED
        ) from None
    path = directory / layout.RUN_LOCK
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            _remove_empty(created)
            raise DirectoryRefused(
                f"{prefix}: cannot write {shown(directory)}: {_why(e)}", EXIT_FAILED
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise DirectoryRefused(
                f"{prefix}: {shown(directory)} is in use by another run "
                f"(another wiremote command holds {layout.RUN_LOCK})",
                EXIT_USAGE,
            ) from None
        # The holder before us may have removed the file between our open and our lock: then
        # ours is an orphan, and a third process may hold a new one at the path. Start again.
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(path))
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    lock = DirectoryLock(directory, fd, created)
    if fresh:
        found = holds_run(directory)
        if found is not None and not force:
            lock.release()
            raise DirectoryRefused(
                f"{prefix}: {shown(directory)} holds a run ({found}); "
                "give another --out, or --force to replace it",
                EXIT_USAGE,
            )
        if found is not None:
            try:
                clear_run(directory)
            except OSError as e:
                lock.release()
                raise DirectoryRefused(
                    f"{prefix}: cannot clear {shown(directory)}: {_why(e)}", EXIT_FAILED
                ) from None
    return lock


def add_force_option(parser: Any) -> None:
    """--force for the commands that write a fresh run directory (sim, run, soak)."""
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace the run already in --out (its logs and results are deleted first); without it a "
        "directory holding a run is refused. A directory another wiremote process is writing is always "
        "refused",
    )
