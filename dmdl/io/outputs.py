"""Files dmdl writes at a user's request (``--log``, ``--plot``, ``--dot``, ``:log``, ``:plot``).

Two rules keep a typo from destroying a file (docs/safety.md):

* **No overwriting what dmdl did not write.**  An existing file is replaced only when it is a
  previous output of the same kind: a log whose first line is a dmdl log header (a CSV
  header, or a JSON-lines run record or sample), a picture that carries dmdl's mark in its
  metadata (PNG, SVG, PDF; a GIF or MP4 animation's comment), a DOT file that starts with
  dmdl's comment.
  Anything else needs ``force`` (``--force`` on the command line).
* **No following symlinks.**  The last component of the path must not be a symlink (it could
  point anywhere, out of the directory the user named); the file is opened with
  ``O_NOFOLLOW``, so a link planted between the check and the open is refused too.  A path
  that exists and is not a regular file (a directory, a device, a FIFO) is refused.
"""

from __future__ import annotations

__all__ = ["OutputError", "MARK", "check_output", "open_output", "is_previous_output"]

import json
import os
import re
import stat
from pathlib import Path
from typing import IO, Literal

from dmdl.errors import DmdlError

Kind = Literal["log", "plot", "dot"]

MARK = "dmdl"
"""The word dmdl puts in what it writes: the ``Software``/``Creator`` metadata of a picture and
the first comment of a DOT file."""

_LOG_HEADER = "t,j,mode,atom,"
_JSONL_TYPES = ("sample", "transition", "truncated")
# the comment dmdl's GIF and MP4 animations carry: "dmdl <version> animation" (any version)
_ANIMATION_MARK = re.compile(re.escape(MARK.encode()) + rb" [0-9A-Za-z.+_-]+ animation")
DOT_HEADER = "// written by dmdl check --dot\n"
"""The first line of a DOT file dmdl writes (what lets the next run overwrite it)."""


class OutputError(DmdlError, OSError):
    """An output path dmdl refuses to write (or cannot)."""


def _head(path: Path, size: int = 4096) -> bytes:
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    try:
        return os.read(fd, size)
    finally:
        os.close(fd)


def _tail(path: Path, size: int = 1 << 16) -> bytes:
    with open(path, "rb") as f:
        f.seek(max(0, os.fstat(f.fileno()).st_size - size))
        return f.read()


def is_previous_output(path: str | os.PathLike, kind: Kind) -> bool:
    """True when the regular file at ``path`` is something dmdl wrote as ``kind``."""
    p = Path(path)
    try:
        head = _head(p, 1 << 16 if kind == "plot" else 4096)
    except OSError:
        return False
    if kind == "log":
        first = head.split(b"\n", 1)[0].decode("utf-8", "replace").strip()
        if first.startswith(_LOG_HEADER):
            return True
        try:
            rec = json.loads(first)
        except ValueError:
            return False
        if not isinstance(rec, dict):
            return False
        # a JSON-lines log begins with its run record (older ones with a sample)
        return (rec.get("type") == "run" and "dmdl" in rec) or (rec.get("type") in _JSONL_TYPES and "t" in rec)
    if kind == "dot":
        return head.startswith(DOT_HEADER.encode())
    # a picture: matplotlib writes metadata={"Software"/"Creator": "dmdl ..."} in the format's
    # own field, near the start of a PNG (a tEXt chunk) or an SVG (<dc:title>), at the end of a
    # PDF (its /Info). The field is required, not the bare word: a note that says "dmdl " is not
    # a picture dmdl drew, and must not be overwritten
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return f"tEXtSoftware\x00{MARK} ".encode() in head
    if head.lstrip().startswith((b"<?xml", b"<svg")):
        return f"<dc:title>{MARK} ".encode() in head
    animation = head.startswith(b"GIF89a") or head[4:8] == b"ftyp"  # an MP4's first box
    if not (animation or head.startswith(b"%PDF-")):
        return False
    try:
        tail = _tail(p)
    except OSError:
        return False
    if animation:  # the comment of a GIF's first frame, or the MP4's metadata (often at its end)
        return _ANIMATION_MARK.search(head) is not None or _ANIMATION_MARK.search(tail) is not None
    return f"/Creator ({MARK} ".encode() in tail


def check_output(path: str | os.PathLike, kind: Kind, *, force: bool = False, what: str = "") -> Path:
    """Check that ``path`` may be written as ``kind``; return it as a Path.

    Raises :class:`OutputError` for a symlink, something that is not a regular file, a
    missing or unwritable directory, or an existing file that is not a previous output of
    the same kind (unless ``force``).
    """
    p = Path(path)
    label = what or {"log": "log", "plot": "plot", "dot": "DOT file"}[kind]
    try:
        st = os.lstat(p)
    except FileNotFoundError:
        st = None
    except OSError as e:
        raise OutputError(f"cannot write {label} {p}: {e.strerror}") from None
    if st is not None:
        if stat.S_ISLNK(st.st_mode):
            raise OutputError(
                f"refusing to write {label} {p}: it is a symbolic link (to {os.readlink(p)!r}); "
                "dmdl never writes through a link: name the real file"
            )
        if not stat.S_ISREG(st.st_mode):
            raise OutputError(f"refusing to write {label} {p}: it exists and is not a regular file")
        if not force and not is_previous_output(p, kind):
            raise OutputError(
                f"refusing to overwrite {p}: it exists and is not a {label} dmdl wrote; "
                "choose another path, or pass --force to replace it"
            )
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise OutputError(f"cannot write {label} {p}: the directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"cannot write {label} {p}: the directory {parent} is not writable")
    return p


def open_output(path: str | os.PathLike, kind: Kind, *, force: bool = False, binary: bool = False,
                what: str = "") -> IO:
    """:func:`check_output`, then open ``path`` for writing without following a symlink."""
    p = check_output(path, kind, force=force, what=what)
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(p, flags, 0o666)
    except OSError as e:
        raise OutputError(f"cannot write {what or kind} {p}: {e.strerror}") from None
    if binary:
        return os.fdopen(fd, "wb")
    return os.fdopen(fd, "w", newline="", encoding="utf-8", buffering=1)
