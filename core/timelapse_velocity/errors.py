"""One exception root for Time-lapse Velocity.

Every subclass also inherits a builtin so callers may catch either
(``except InputError`` or ``except ValueError``). Messages name the file, the
field (key) and what was expected.
"""

from __future__ import annotations


class TimelapseVelocityError(Exception):
    """Root of every error raised on purpose by this package."""


class InputError(TimelapseVelocityError, ValueError):
    """Bad user input: a file, a key or a value that is not what was expected."""

    def __init__(self, message: str, *, path=None, key: str | None = None):
        where = []
        if path is not None:
            where.append(str(path))
        if key:
            where.append(f"[{key}]")
        prefix = (" ".join(where) + ": ") if where else ""
        super().__init__(prefix + message)
        self.message = message
        self.path = path
        self.key = key


class ConfigError(InputError):
    """project.toml is invalid (file, key and the expectation are in the message)."""


class MissingFileError(InputError, FileNotFoundError):
    """A file or folder named in the project does not exist."""


class CRSError(InputError):
    """An unknown, missing or inconsistent coordinate reference system."""


class RegistrationError(TimelapseVelocityError, RuntimeError):
    """Image-to-geometry registration failed (too few matches, no convergence...)."""


class TrackingError(TimelapseVelocityError, RuntimeError):
    """Point tracking could not run (e.g. no usable frames in a batch)."""


class DependencyError(TimelapseVelocityError, ImportError):
    """An optional dependency or model weight file is missing; the message says what to install."""


class LockError(TimelapseVelocityError, RuntimeError):
    """Another run holds the lock on the same output folder."""


def require_columns(
    table, required, what: str, *, key: str | None = None, path=None, meaning=None
) -> None:
    """InputError unless the DataFrame ``table`` has every column of ``required``: names
    ``what`` the table is (e.g. "tracks3d"), the missing columns (with what each holds, from
    the mapping ``meaning``, when given) and the expected ones; ``key`` (default ``what``)
    and ``path`` say where it came from."""
    missing = [c for c in required if c not in table.columns]
    if missing:
        held = f" ({'; '.join(f'{c!r}: {meaning[c]}' for c in missing)})" if meaning else ""
        raise InputError(
            f"{what} lacks column(s) {missing}{held}; expected {list(required)}",
            path=path,
            key=what if key is None else key,
        )
