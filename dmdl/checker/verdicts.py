"""The checker's verdicts, kept: ``dmdl check`` on a script it has checked before, unchanged.

A check is a pure function of the script's bytes, the name it is shown under, the options
(``--delay``, ``--json``), the code that checks it (dmdl, its numeric libraries, the plugins of
the entry points) and a few environment variables; re-checking an unchanged script (the common
case while editing others, in a Makefile, in an editor's on-save hook) can read the verdict back
instead of importing numpy and designing every controller again, as compilers' incremental
caches do.  ``dmdl run`` uses the same record to skip the checker's nominal simulation, which the
kept verdict already passed (it still designs every controller, and runs).

The key is a SHA-256 over

- the script's bytes, its name as given, the check's options;
- every file of the installed dmdl package (path, size, modification time: what Python's own
  bytecode cache trusts), and the same of numpy's, scipy's and Lark's ``__init__``/version files;
- Python's version and platform, and the modification time of every directory on ``sys.path``
  (installing or removing a distribution, a plugin among them, changes its directory);
- the environment variables that change a check (``DMDL_NATIVE``, ``DMDL_NO_JIT``, ``CC``,
  ``OPENBLAS_CORETYPE``...);

and a kept verdict also lists the files of every non-dmdl module the check imported (a plugin's
plant or controller, an editable install's source): it is used only while they are unchanged.
Nothing is kept with ``DMDL_NO_CACHE=1`` or without dmdl's private cache directory, and only
verdicts (exit 0 or 1), never an internal error.  Files live in ``$XDG_CACHE_HOME/dmdl/verdicts``.
"""

from __future__ import annotations

__all__ = ["Verdict", "lookup", "store", "read_script", "FORMAT"]

import hashlib
import json
import os
import stat
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pathlib import Path

#: the layout of the kept files (and of their keys): a new one never reads an old one
FORMAT = 1
_ENV = ("DMDL_NATIVE", "DMDL_NO_JIT", "CC", "OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES", "DMDL_PARSER_CACHE",
        "OPENBLAS_NUM_THREADS")
_LIBRARIES = (("numpy", ("__init__.py", "version.py")), ("scipy", ("__init__.py", "version.py")),
              ("lark", ("__init__.py",)))


class Verdict:
    """A kept check: whether the script was accepted, and what ``dmdl check`` printed.

    (A plain class, not a dataclass: a kept verdict is read before anything else is imported.)"""

    __slots__ = ("ok", "stdout", "stderr", "code")

    def __init__(self, ok: bool, stdout: str, stderr: str, code: int) -> None:
        self.ok, self.stdout, self.stderr, self.code = ok, stdout, stderr, code

    def __repr__(self) -> str:
        return f"Verdict(ok={self.ok}, code={self.code})"


def _enabled() -> str | None:
    if os.environ.get("DMDL_NO_CACHE", "0").strip() not in ("", "0"):
        return None
    from dmdl.cache import private_cache_directory

    folder = private_cache_directory()
    return None if folder is None else os.path.join(folder, "verdicts")


def _tree_identity(h: hashlib._Hash, root: str) -> None:
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
        for name in sorted(filenames):
            if name.endswith((".py", ".lark", ".so", ".pyd", ".h", ".json")):
                path = os.path.join(dirpath, name)
                try:
                    st = os.stat(path)
                except OSError:
                    continue
                h.update(f"{os.path.relpath(path, root)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())


def _file_identity(path: str) -> str:
    try:
        st = os.stat(path)
        return f"{st.st_size}:{st.st_mtime_ns}"
    except OSError:
        return "absent"


_INSTALLED: hashlib._Hash | None = None  # the installed files' part of the key, hashed once


def _environment_key() -> hashlib._Hash:
    """A hash of everything but the script and options.  The installed files (dmdl's tree, the
    libraries' version files) are walked once per process; ``sys.path`` and the environment
    variables, which a process may change, every time."""
    global _INSTALLED
    if _INSTALLED is None:
        _INSTALLED = _hash_installed()
    h = _INSTALLED.copy()
    for entry in sys.path:
        h.update(f"path {entry}\0{_file_identity(entry or '.')}\n".encode())
    for var in _ENV:
        h.update(f"env {var}={os.environ.get(var, '')}\n".encode())
    return h


def _hash_installed() -> hashlib._Hash:
    import importlib.util

    h = hashlib.sha256(f"dmdl-verdict {FORMAT}\0{sys.version}\0{sys.platform}\0{sys.executable}\n".encode())
    _tree_identity(h, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the dmdl package
    for package, files in _LIBRARIES:
        spec = importlib.util.find_spec(package)
        base = os.path.dirname(spec.origin) if spec is not None and spec.origin else ""
        for f in files:
            h.update(f"{package}/{f}\0{_file_identity(os.path.join(base, f)) if base else 'absent'}\n".encode())
    return h


def _key(data: bytes, name: str, options: dict[str, object]) -> str:
    h = _environment_key()
    h.update(f"name {name}\0options {json.dumps(options, sort_keys=True)}\0script {len(data)}\n".encode())
    h.update(data)
    return h.hexdigest()


def _read(path: str) -> dict[str, object] | None:
    from dmdl.cache import read_private_json

    data = read_private_json(path)
    return data if isinstance(data, dict) else None


def lookup(data: bytes, name: str, options: dict[str, object]) -> Verdict | None:
    """The kept verdict of this exact check, or None (never checked so, or something changed)."""
    folder = _enabled()
    if folder is None:
        return None
    key = _key(data, name, options)
    rec = _read(os.path.join(folder, key[:40] + ".json"))
    if rec is None or rec.get("key") != key:
        return None
    modules = rec.get("modules")
    if not isinstance(modules, dict) or any(_file_identity(p) != ident for p, ident in modules.items()):
        return None  # a plugin's (or an editable install's) source changed since
    try:
        return Verdict(bool(rec["ok"]), str(rec["stdout"]), str(rec["stderr"]), int(rec["code"]))  # type: ignore[call-overload]
    except (KeyError, TypeError, ValueError):
        return None


def _imported_files() -> dict[str, str]:
    """The source files of the modules imported so far that are not dmdl's, the standard library's
    or a library already in the key: the plugins a check may have used."""
    import sysconfig

    skip = [os.path.dirname(os.path.dirname(os.path.abspath(__file__)))]
    for key in ("stdlib", "platstdlib"):
        p = sysconfig.get_paths().get(key)
        if p:
            skip.append(os.path.abspath(p))
    out: dict[str, str] = {}
    for module in list(sys.modules.values()):
        path = getattr(module, "__file__", None)
        if not path:
            continue
        path = os.path.abspath(path)
        top = module.__name__.partition(".")[0]
        if top in ("numpy", "scipy", "lark", "rich", "serial", "prompt_toolkit") or any(
                path.startswith(s + os.sep) for s in skip):
            continue
        out[path] = _file_identity(path)
    return out


def store(data: bytes, name: str, options: dict[str, object], verdict: Verdict) -> None:
    """Keep ``verdict`` for this exact check (quietly nothing when it cannot be kept)."""
    folder = _enabled()
    if folder is None or verdict.code not in (0, 1):
        return
    from dmdl.cache import _write_private

    try:
        os.makedirs(folder, mode=0o700, exist_ok=True)
    except OSError:
        return
    key = _key(data, name, options)
    rec = {"key": key, "ok": verdict.ok, "stdout": verdict.stdout, "stderr": verdict.stderr, "code": verdict.code,
           "modules": _imported_files()}
    _write_private(os.path.join(folder, key[:40] + ".json"), rec, ".verdict-")


_MAX_KEYED = 1 << 22  # a script this large is not kept (the checker refuses far smaller ones)


def read_script(path: Path) -> bytes | None:
    """The script's bytes, or None: unreadable, not a regular file (a pipe, /dev/zero) or too
    large; the checker then reads and judges it itself, and nothing is kept."""
    try:
        with open(path, "rb") as f:
            if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
                return None
            data = f.read(_MAX_KEYED + 1)
    except OSError:
        return None
    return data if len(data) <= _MAX_KEYED else None
