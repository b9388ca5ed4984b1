"""dmdl's private cache directory and its safe file helpers (no heavy imports: the fast start).

The parser's tables (:mod:`dmdl.parser.loader`), the certified regions
(:mod:`dmdl.control.certify`), cached design arrays, compiled user models
(:mod:`dmdl.plants.codegen`) and kept verdicts (:mod:`dmdl.checker.verdicts`) all live in
``$XDG_CACHE_HOME/dmdl``, under the same rules: a real directory owned by this user, mode 0700;
files read only if they are regular files owned by this user and writable by no one else;
written atomically, never through a symlink.
"""

from __future__ import annotations

__all__ = ["private_cache_directory", "read_private_json"]

import json
import os
import stat
from typing import Any


def _private(path: str, uid: int, *, kind: int, private: bool) -> bool:
    """``path`` is of ``kind`` (not a symlink), owned by ``uid``, writable by no one else (and,
    with ``private``, not readable by anyone else either)."""
    st = os.lstat(path)
    mask = 0o077 if private else 0o022
    return stat.S_IFMT(st.st_mode) == kind and st.st_uid == uid and not st.st_mode & mask


def private_cache_directory() -> str | None:
    """dmdl's cache directory, ``$XDG_CACHE_HOME/dmdl`` (default ``~/.cache/dmdl``), created mode
    0700, or None: where there are no user ids (Windows), for a relative ``XDG_CACHE_HOME`` (an
    unexpanded ~ is not a place to trust), or unless it and its parent are real directories
    owned by this user and writable by no one else, the directory itself private.  The parser
    tables and the certified regions (:mod:`dmdl.control.certify`) are kept there."""
    if not hasattr(os, "getuid"):
        return None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    if not os.path.isabs(base):
        return None
    folder = os.path.join(base, "dmdl")
    uid = os.getuid()
    try:
        os.makedirs(folder, mode=0o700, exist_ok=True)
        if not (_private(base, uid, kind=stat.S_IFDIR, private=False)
                and _private(folder, uid, kind=stat.S_IFDIR, private=True)):
            return None
    except OSError:
        return None
    return folder



def read_private_json(path: str) -> Any | None:
    """The JSON in ``path`` if it is a regular file of this user that no one else can write (read
    without following a symlink), else None: absent, unsafe or corrupt all mean "compute it"."""
    try:
        if not _private(path, os.getuid(), kind=stat.S_IFREG, private=False):
            return None
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        with os.fdopen(fd, "r", encoding="utf-8") as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


def _write_private(path: str, data: Any, prefix: str) -> None:
    """Write ``data`` as JSON atomically (a private temporary file, then ``os.replace``), never
    through a symlink; failures are ignored (a cache)."""
    import tempfile  # only to write: a warm start reads

    tmp = None
    try:
        if os.path.islink(path):
            return
        fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=os.path.dirname(path))
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(data, fh, separators=(",", ":"))
        os.replace(tmp, path)
        tmp = None
    except (OSError, TypeError, ValueError):
        pass
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
