"""The project's error root and the one rule for identifiers that become file names.

Every error that reaches a user as "bad input" or "the system refused" derives from
:class:`UwbledgerError`, so the command line can print it as one line. Subclasses keep
their older bases (``ValueError``, ``RuntimeError``) for callers that catch those.

:data:`SAFE_NAME_PATTERN` is the rule for organisation names, MSP ids, user names and
other identifiers that are used as path components or ledger keys: it is checked by the
scenario and mapping schemas and by the contracts (one definition, here).
"""

from __future__ import annotations

import errno
import re


class UwbledgerError(Exception):
    """Root of the project's typed errors; ``str(exc)`` is one line naming the problem."""


#: An identifier: starts with a letter or digit, then letters, digits, '.', '_', '-';
#: at most 64 characters. Never '/', never '..' as a whole, never empty, never hidden.
SAFE_NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}"
_SAFE_NAME = re.compile(SAFE_NAME_PATTERN)


def is_safe_name(value: object) -> bool:
    """True if ``value`` is a str matching :data:`SAFE_NAME_PATTERN` in full."""
    return isinstance(value, str) and _SAFE_NAME.fullmatch(value) is not None


_OS_REASONS = {
    errno.ENOSPC: "no space left on device (the disk is full)",
    errno.EDQUOT: "disk quota exceeded",
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.EISDIR: "is a folder, not a file",
    errno.EEXIST: "already exists",
    errno.ENOENT: "no such file or folder",
    errno.ENAMETOOLONG: "file name too long",
    errno.ELOOP: "is a symbolic link (refused) or a link loop",
}


def describe_os_error(exc: OSError) -> str:
    """One line for an OSError: the path it names and the reason in words."""
    reason = _OS_REASONS.get(exc.errno or -1) or (exc.strerror or str(exc))
    where = exc.filename if exc.filename is not None else ""
    return f"{where}: {reason}" if where != "" else reason
