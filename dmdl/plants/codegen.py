"""C from a model's one definition: the compiled catalogue, and user plants compiled on first use.

``python -m dmdl.plants.codegen`` traces every catalogue model's ``equations`` (see
:mod:`dmdl.plants.model`) and writes ``dmdl/plants/_models.h``, the vector fields that the
compiled integrator :mod:`dmdl.plants._native` includes.  The file is checked in (an install
needs only a C compiler) and ``tests/test_codegen.py`` fails when it differs from what this
module generates, so a model edited without regenerating cannot ship.  ``--check`` exits 1 when
the file is stale instead of writing it.  The catalogue's fields call dmdl's own sine and cosine
(``dmdl_math.h``) and are inlined into each model's 8-row loop for the batch engine, which the
compiler vectorises with the same bits.

A plant from outside the catalogue (an entry point of the group ``dmdl.plants``) written in the
same form is compiled on first use by :func:`compiled_model`: the same C, built with the system's
C compiler (``$CC``, else ``cc``) into a shared library in dmdl's private cache directory, keyed
by the hash of its source, and handed to the integrator as a function pointer.  Without a
compiler the plant runs on the Python path, and ``dmdl plants NAME`` says why.

Every generated function has the signature of ``rhs_fn`` in ``_native.c``::

    void f(const double *k, const double *x, const double *u, double *dx)

with ``k`` the model's constants in the order of :meth:`Plant.constants`.
"""

from __future__ import annotations

__all__ = ["CompiledModel", "c_function", "compiled_model", "generate_catalogue", "model_key", "main"]

import os
import re
import stat
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from dmdl.plants.model import Expr, Trace, trace

if TYPE_CHECKING:
    from dmdl.plants.base import Plant

_HEADER = Path(__file__).with_name("_models.h")
_BINARY = {"+": "+", "-": "-", "*": "*", "/": "/"}
#: ``-ffp-contract=off``: no fused multiply-adds, so the compiled model returns the bits the
#: scalar Python path computes, on every target.
CFLAGS: tuple[str, ...] = ("-O2", "-ffp-contract=off", "-fPIC", "-shared")


def model_key(cls: type) -> str:
    """The key of a model's definition: ``module:qualname`` of the class that defines ``equations``."""
    owner = next(k for k in cls.__mro__ if "equations" in vars(k))
    return f"{owner.__module__}:{owner.__qualname__}"


def _literal(v: float) -> str:
    r = repr(float(v))
    if r in ("inf", "-inf", "nan"):
        return {"inf": "INFINITY", "-inf": "(-INFINITY)", "nan": "NAN"}[r]
    if "e" not in r and "." not in r:
        r += ".0"
    return f"({r})" if r.startswith("-") else r


def _emit_body(tr: Trace, functions: dict[str, str] | None = None) -> list[str]:
    """The statements of the function body: one temporary per node used more than once.
    ``functions`` renames math functions (``{"sin": "dmdl_sin"}``); the rest keep their C names."""
    rename = functions or {}
    uses = [0] * len(tr.tape)
    for node in tr.tape:
        for a in node.args:
            uses[a.index] += 1
    for o in tr.outputs:
        uses[o.index] += 1
    names: dict[int, str] = {}
    lines: list[str] = []

    def ref(node: Expr) -> str:
        if node.index in names:
            return names[node.index]
        if node.op == "x":
            return f"x[{node.value}]"
        if node.op == "u":
            return f"u[{node.value}]"
        if node.op == "k":
            return f"k[{node.value}]"
        if node.op == "const":
            return _literal(node.value)
        return expr(node)

    def expr(node: Expr) -> str:
        a = [ref(arg) for arg in node.args]
        if node.op in _BINARY:
            return f"({a[0]} {_BINARY[node.op]} {a[1]})"
        if node.op == "neg":
            return f"(-{a[0]})"
        return f"{rename.get(node.op, node.op)}({', '.join(a)})"

    for node in tr.tape:
        if node.op in ("x", "u", "k", "const") or uses[node.index] < 2:
            continue
        text = expr(node)
        name = f"t{len(names)}"
        lines.append(f"    const double {name} = {_strip(text)};")
        names[node.index] = name
    for i, o in enumerate(tr.outputs):
        lines.append(f"    dx[{i}] = {_strip(ref(o))};")
    return lines


def _strip(text: str) -> str:
    """Drop one pair of outer parentheses (``(a + b)`` -> ``a + b``) when they enclose it all."""
    if not (text.startswith("(") and text.endswith(")")):
        return text
    depth = 0
    for i, ch in enumerate(text):
        depth += ch == "("
        depth -= ch == ")"
        if depth == 0 and i < len(text) - 1:
            return text
    return text[1:-1]


def c_function(name: str, tr: Trace, comment: str = "", functions: dict[str, str] | None = None) -> str:
    """The C function ``name`` of a traced model; ``functions`` renames math functions in it."""
    head = f"/* {comment} */\n" if comment else ""
    args = ("const double *k, const double *x, const double *u, double *dx")
    unused = []
    for what in ("k", "x", "u"):
        if not any(node.op == what for node in tr.tape):
            unused.append(f"    (void){what};")
    body = "\n".join(unused + _emit_body(tr, functions))
    return f"{head}static void\n{name}({args})\n{{\n{body}\n}}\n"


def _trace_plant(plant: Plant) -> Trace:
    eqs = type(plant).equations
    if eqs is None:
        from dmdl.plants.model import ModelFormError

        raise ModelFormError(f"{type(plant).__qualname__} has no equations to trace")
    return trace(eqs, plant.n_states, plant.n_inputs, tuple(plant.constants()))


def _c_ident(key: str) -> str:
    return "f_" + re.sub(r"[^0-9A-Za-z]+", "_", key.split(":")[-1]).lower()


# -- the catalogue -----------------------------------------------------------------------------

#: The catalogue's sine and cosine: dmdl's own (dmdl_math.h), whose bits do not change when the
#: batch engine's 8-lane fields are vectorised; a user plant compiled on first use keeps libm's.
_TRIG = {"sin": "dmdl_sin", "cos": "dmdl_cos"}


def generate_catalogue() -> str:
    """The text of ``_models.h``: every catalogue model's vector field and the model table."""
    from dmdl.plants import CATALOGUE, model_class

    seen: dict[str, tuple[str, Plant]] = {}
    for name in CATALOGUE:
        cls = model_class(name)
        key = model_key(cls)
        if key not in seen:
            seen[key] = (name, cls())
    parts = [
        "/* Generated by `python -m dmdl.plants.codegen` from the models' equations: do not edit.",
        " * Each function is its model's `equations` (in dmdl/plants) traced operation for",
        " * operation, in Python's evaluation order; tests/test_codegen.py checks it is current. */",
        "",
        "#ifndef DMDL_MODELS_H",
        "#define DMDL_MODELS_H",
        "",
        "#include \"dmdl_math.h\" /* dmdl_sin, dmdl_cos: the same bits scalar and vectorised */",
        "",
    ]
    rows, lanes, lane_rows = [], [], []
    for key, (name, plant) in seen.items():
        tr = _trace_plant(plant)
        ident = _c_ident(key)
        consts = " ".join(tr.constants)
        fn = c_function(ident, tr, f"{key} ({plant.source}); k = ({', '.join(tr.constants)})", _TRIG)
        parts.append(fn.replace("static void\n", "static DMDL_INLINE void\n", 1))
        rows.append(f'    {{"{key}", {ident}, {tr.n}, {tr.m}, {len(tr.constants)}, "{consts}"}},')
        lanes.append(f"DMDL_LANES({ident}, {tr.n}, {tr.m})")
        lane_rows.append(f"    {ident}_lanes,")
    parts += [
        "#define N_MODELS " + str(len(rows)),
        "",
        "static const ModelSpec MODELS[N_MODELS] = {",
        *rows,
        "};",
        "",
        "/* Each model's field for DOP853_LANES rows at once (dop853_sample_rows()): its function",
        " * above, inlined, lane by lane, so each lane has the bits of one evaluation.  Only where",
        " * dop853.h is included first (the Python extension). */",
        "#ifdef DOP853_LANES",
        "#define DMDL_LANES(f, N, M)                                                                \\",
        "    DOP853_CLONES static void f##_lanes(const double *restrict k, size_t ks,               \\",
        "                                        const double *restrict X, const double *restrict U,\\",
        "                                        double *restrict DX)                               \\",
        "    {                                                                                    \\",
        "        for (size_t l = 0; l < DOP853_LANES; l++) {                                      \\",
        "            double x[N], u[(M) > 0 ? (M) : 1] = {0.0}, dx[N];                            \\",
        "            for (int i = 0; i < (N); i++) x[i] = X[i * DOP853_LANES + l];                \\",
        "            for (int j = 0; j < (M); j++) u[j] = U[j * DOP853_LANES + l];                \\",
        "            f(k + l * ks, x, u, dx);                                                     \\",
        "            for (int i = 0; i < (N); i++) DX[i * DOP853_LANES + l] = dx[i];              \\",
        "        }                                                                                \\",
        "    }",
        *lanes,
        "",
        "static const dop853_rhs_lanes MODEL_LANES[N_MODELS] = {",
        *lane_rows,
        "};",
        "#endif /* DOP853_LANES */",
        "",
        "#endif /* DMDL_MODELS_H */",
        "",
    ]
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    """``python -m dmdl.plants.codegen [--check]``: regenerate (or check) ``_models.h``."""
    args = sys.argv[1:] if argv is None else argv
    text = generate_catalogue()
    current = _HEADER.read_text() if _HEADER.exists() else ""
    if "--check" in args:
        if text != current:
            print(f"{_HEADER} is stale: run `python -m dmdl.plants.codegen`", file=sys.stderr)
            return 1
        print(f"{_HEADER} is current")
        return 0
    if text != current:
        _HEADER.write_text(text)
        print(f"wrote {_HEADER}")
    else:
        print(f"{_HEADER} is current")
    return 0


# -- user plants, compiled on first use --------------------------------------------------------


@dataclass(frozen=True)
class CompiledModel:
    """A user plant's vector field compiled to a shared library.

    ``address`` is the C function pointer the integrator calls; ``library`` the shared object
    (kept loaded for the life of the process); ``path`` where it lives in the cache.
    """

    address: int
    path: Path
    library: object


_COMPILED: dict[str, CompiledModel | str] = {}


def _compiler() -> str | None:
    import shutil

    cc = os.environ.get("CC") or "cc"
    return shutil.which(cc.split()[0]) and cc


def compiled_model(plant: Plant) -> CompiledModel | str:
    """The compiled vector field of ``plant`` (a user plant in the one-definition form), or the
    reason there is none (a string: no compiler, a compiler error, ``DMDL_NO_JIT=1``).

    The library is cached on disk by the hash of its C source (and reused by every later
    process), and in memory by model key.
    """
    from dmdl.errors import DmdlError

    key = model_key(type(plant))
    if key in _COMPILED:
        return _COMPILED[key]
    if os.environ.get("DMDL_NO_JIT", "") not in ("", "0"):
        return "DMDL_NO_JIT is set"
    try:
        tr = _trace_plant(plant)
    except DmdlError as exc:
        _COMPILED[key] = f"its equations are not in the traceable form ({exc})"
        return _COMPILED[key]
    source = "#include <math.h>\n\n" + c_function("dmdl_rhs", tr, key).replace("static void", "void", 1)
    result = _build(source)
    _COMPILED[key] = result
    return result


def _build(source: str) -> CompiledModel | str:
    # imported here: only a user plant's first use compiles anything
    import ctypes
    import hashlib
    import subprocess
    import tempfile

    from dmdl.parser.loader import private_cache_directory

    cc = _compiler()
    if cc is None:
        return f"no C compiler ({os.environ.get('CC') or 'cc'} is not on PATH)"
    digest = hashlib.sha256((source + "\0" + " ".join(CFLAGS) + "\0" + cc).encode()).hexdigest()[:24]
    folder = private_cache_directory()
    if folder is None:
        return "no private cache directory to keep the compiled model in ($XDG_CACHE_HOME/dmdl)"
    cache = Path(folder) / "models"
    try:
        cache.mkdir(mode=0o700, exist_ok=True)
    except OSError as exc:
        return f"no cache directory for compiled models ({exc})"
    lib = cache / f"{digest}.so"
    from dmdl.cache import _private

    try:  # loading a shared object runs its code: only one this user wrote, as for every cache file
        if not _private(str(cache), os.getuid(), kind=stat.S_IFDIR, private=True):
            return f"the compiled-model cache {cache} is not a private directory of this user"
        trusted = os.path.lexists(lib) and _private(str(lib), os.getuid(), kind=stat.S_IFREG, private=False)
    except OSError as exc:
        return f"the compiled-model cache is unusable ({exc})"
    if os.path.lexists(lib) and not trusted:
        return f"{lib} is not a file of this user that no one else can write: not loaded"
    if not trusted:
        with tempfile.TemporaryDirectory(dir=cache) as tmp:
            src = Path(tmp) / "model.c"
            src.write_text(source)
            out = Path(tmp) / "model.so"
            try:
                proc = subprocess.run([*cc.split(), *CFLAGS, "-o", str(out), str(src), "-lm"],
                                      capture_output=True, text=True, timeout=120)
            except (OSError, subprocess.TimeoutExpired) as exc:
                return f"the C compiler failed to run ({exc})"
            if proc.returncode != 0:
                first = (proc.stderr.strip().splitlines() or ["no message"])[0]
                return f"the C compiler refused the generated model ({first})"
            os.replace(out, lib)  # atomic: a concurrent process sees the whole library or none
    try:
        handle = ctypes.CDLL(str(lib))
        address = ctypes.cast(handle.dmdl_rhs, ctypes.c_void_p).value
    except (OSError, AttributeError) as exc:
        return f"the compiled model does not load ({exc})"
    if not address:
        return "the compiled model has no dmdl_rhs"
    return CompiledModel(address=int(address), path=lib, library=handle)


if __name__ == "__main__":  # pragma: no cover - the development command
    raise SystemExit(main())
