"""The controller registry: every controller a script can name after ``with``.

``atom balance = hold up with lqr(Q = diag(1, 1, 100, 1), R = 1)`` names the controller ``lqr``
with two parameters.  Each controller is declared once, next to its mathematics, by a
:class:`ControllerSpec`: its name, the atom kinds it serves, its typed parameters (kind, unit,
default, validation), the plants it serves (by name, or by what the plant provides, such as
:meth:`~dmdl.plants.base.Plant.vertical_link`), the moves it makes, and its builder
``build(req: DesignRequest) -> Design``, which designs it on the plant model at the atom's
points.  The built-in declarations live in :mod:`dmdl.control.lqr` (``lqr``,
``thesis_riccati``), :mod:`dmdl.control.sampled` (``dlqr``), :mod:`dmdl.control.fla`,
:mod:`dmdl.control.mingain`, :mod:`dmdl.control.affine`, :mod:`dmdl.control.swingup`
(``swingup``, ``energy``), :mod:`dmdl.control.pulses` (``dumbbell``, ``bean``) and
:mod:`dmdl.control.circling`.

This module is the registry itself: lookup (:func:`spec`, :data:`CONTROLLERS`), listing
(:func:`names`, :func:`origin`), :func:`register` for a controller defined in Python, and the
entry-point group ``dmdl.controllers`` through which an installed package adds controllers
(docs/control.md, "Adding a controller").  The checker validates a script against the
declarations (unknown controllers and parameters with did-you-mean, dimensions, shapes, what
each serves) and the executor gets ready-made controller factories from the builders.

Everything is loaded on first need: importing this module imports no controller module; a
built-in's module is imported when that controller is first looked up; the entry points are
read when a name that is not built in is looked up or when the controllers are listed, and each
one is imported when it is first used.
"""

from __future__ import annotations

__all__ = [
    "ATOM_KINDS",
    "PARAM_UNITS",
    "BUILTIN",
    "ENTRY_POINT_GROUP",
    "ControllerEntryPointError",
    "ParamSpec",
    "PlantRule",
    "ControllerSpec",
    "DesignRequest",
    "Design",
    "CONTROLLERS",
    "controller",
    "plants_named",
    "register",
    "unregister",
    "spec",
    "names",
    "origin",
    "ignored",
    "rescan",
    "design",
    "serving",
    "at_point",
]

import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from dmdl.errors import ControlDesignError, DmdlError, ParameterError, UnknownNameError

if TYPE_CHECKING:
    from dmdl.control.base import Controller
    from dmdl.control.certify import CertifiedRegion
    from dmdl.control.roa import Region
    from dmdl.plants.base import Plant

#: the atom kinds of the language (docs/language.md, "Atoms")
ATOM_KINDS: frozenset[str] = frozenset({"hold", "move", "turn", "circle", "affine"})
#: the parameter kinds, each with the SI unit its value reaches the builder in (the checker
#: converts ``500 ms`` to 0.5, ``5 deg`` to rad, ``2 kHz`` to Hz); "" for a plain number or array
PARAM_UNITS: Mapping[str, str] = {
    "number": "", "int": "", "time": "s", "frequency": "Hz", "angle": "rad", "vector": "", "matrix": "",
    "names": "",  # an output map of state names, y = (theta1, theta2): the builder gets their indices
}
#: the origin of the controllers dmdl itself declares
BUILTIN = "built-in"
#: the entry-point group through which other packages add controllers
ENTRY_POINT_GROUP = "dmdl.controllers"

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


class ControllerEntryPointError(DmdlError, ImportError):
    """A controller added through the ``dmdl.controllers`` entry points cannot be used."""

    default_code = "bad-plugin"


# -- declarations -----------------------------------------------------------------------------


@dataclass(frozen=True)
class ParamSpec:
    """A controller parameter.

    Parameters
    ----------
    kind : str
        number, int, time, frequency, angle, vector, matrix, or names (an output map of state
        names); the script's value must have this dimension and shape, and reaches the builder
        in the unit :attr:`unit` (a time in s, an angle in rad, a frequency in Hz).
    default : optional
        The value when the script leaves the parameter out; None: the builder decides (say how
        in ``doc``).
    doc : str
        What it is, for ``dmdl controllers NAME`` and the checker's hints.
    required : bool
        The script must give it (``missing-parameter``).
    check : callable, optional
        ``check(value) -> None | str``: None when a given value is acceptable, else why not; the
        design then fails with ``bad-parameter``, located at the parameter.
    """

    kind: str
    default: Any = None
    doc: str = ""
    required: bool = False
    check: Callable[[Any], str | None] | None = None

    def __post_init__(self) -> None:
        if self.kind not in PARAM_UNITS:
            raise ParameterError(f"a controller parameter's kind is one of {', '.join(PARAM_UNITS)}, "
                                 f"not {self.kind!r}", code="bad-controller")

    @property
    def unit(self) -> str:
        """The SI unit the builder gets the value in ("" for a plain number or array)."""
        return PARAM_UNITS[self.kind]


@dataclass(frozen=True)
class PlantRule:
    """The plants a controller serves: a predicate on the plant, and the same in words.

    A controller that needs some physics of the plant asks for it through the plant's methods
    (:meth:`~dmdl.plants.base.Plant.vertical_link`, :meth:`~dmdl.plants.base.Plant.pendulum_damping`),
    and its rule accepts the plants that provide it; one that is specific to one model's
    parameters says so with :func:`plants_named`.

    Parameters
    ----------
    text : str
        Which plants, in words (``dmdl controllers`` and the refusals): "plants with a single
        vertical link (`Plant.vertical_link()`)".
    accepts : callable
        ``accepts(plant) -> bool``.
    names : frozenset of str, optional
        For a rule by name (:func:`plants_named`), the names.
    reason : callable, optional
        ``reason(controller, plant) -> str``, the sentence that refuses a plant; by default
        ``"{controller} is for {text}, not {plant.name}"``.
    """

    text: str
    accepts: Callable[[Plant], bool]
    names: frozenset[str] | None = None
    reason: Callable[[str, Plant], str] | None = None

    def refuses(self, controller: str, plant: Plant) -> str | None:
        """Why ``controller`` cannot serve ``plant`` under this rule, or None."""
        try:
            if self.accepts(plant):
                return None
            if self.reason is not None:
                return self.reason(controller, plant)
        except Exception as exc:  # noqa: BLE001 - a predicate that cannot judge the plant refuses it
            return f"{controller} cannot judge plant {plant.name}: {type(exc).__name__}: {exc}"
        return f"{controller} is for {self.text}, not {plant.name}"


def plants_named(*plant_names: str) -> PlantRule:
    """The rule of a controller that serves the plants of these names only: one whose law is
    specific to a model's parameters (the circling law of Section 6.2, on
    ``rotary_double_pendulum``)."""
    if not plant_names or not all(isinstance(n, str) and n for n in plant_names):
        raise ParameterError("plants_named: expected one or more plant names", code="bad-controller")
    ns = frozenset(plant_names)
    return PlantRule(" and ".join(f"plant {n}" for n in sorted(ns)), lambda plant: plant.name in ns, names=ns)


@dataclass
class DesignRequest:
    """What a design gets: the plant, the atom kind, its points, the bound, the rate, parameters.

    ``params`` holds every declared parameter (the script's value converted to the parameter's
    unit, else its default) and, for a move onto an orbit, ``orbit`` (the orbit's declaration).
    """

    plant: Plant
    kind: str
    source: NDArray
    target: NDArray
    u_max: NDArray
    rate_hz: float
    params: dict[str, Any]
    turns: int = 0
    u_eq: NDArray | None = None
    #: samples between computing a command and the plant receiving it (a rig's link latency)
    delay_samples: int = 0

    def linearization(self) -> tuple[NDArray, NDArray, NDArray]:
        """``(A, B, u_eq)``: the plant's Jacobians at the target under its feed-forward ``u_eq``."""
        u_eq = np.zeros(self.plant.n_inputs) if self.u_eq is None else self.u_eq
        A, B = self.plant.linearize(self.target, u_eq)
        return A, B, u_eq

    def scalar_bound(self) -> float:
        """The input bound of a plant with one input (a :class:`ParameterError` otherwise)."""
        if self.plant.n_inputs != 1:
            raise ParameterError(f"{self.plant.name} has {self.plant.n_inputs} inputs; this controller drives one")
        return float(self.u_max[0])


@dataclass
class Design:
    """A designed controller: a factory of fresh instances, and for holds the region ``L``."""

    make: Callable[[], Controller]
    region: Region | CertifiedRegion | None = None
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ControllerSpec:
    """The declaration of a controller a script can name.

    Parameters
    ----------
    name : str
        What a script writes after ``with``: ASCII letters, digits and ``_``, not a reserved word.
    kinds : frozenset of str
        The atom kinds it serves (hold, move, turn, circle, affine).
    params : mapping of str to ParamSpec
        Its parameters, in the order ``dmdl controllers`` shows them.
    build : callable
        ``build(req: DesignRequest) -> Design``: the design on the model.  It raises a
        :class:`~dmdl.errors.DmdlError` (``ParameterError`` with ``param=``, ``ControlDesignError``
        with a ``code=``) for what the script asks that it cannot make; the checker locates it.
    doc : str
        What it is, in one line.
    plants : PlantRule, optional
        The plants it serves (None: every plant); a collection of names is turned into
        :func:`plants_named`.
    moves : str
        Which moves (or holds, turns, orbits) it makes, in words, for ``dmdl controllers``.
    serves : callable, optional
        ``serves(req) -> None | str``: for one atom, None when the controller can make it, else
        the reason it cannot (checked before the design, so that a swing-up asked to go from up to
        down is refused rather than run forever).
    """

    name: str
    kinds: frozenset[str]
    params: Mapping[str, ParamSpec]
    build: Callable[[DesignRequest], Design]
    doc: str
    plants: PlantRule | None = None
    moves: str = ""
    serves: Callable[[DesignRequest], str | None] | None = None

    def __post_init__(self) -> None:
        def bad(what: str) -> ParameterError:
            return ParameterError(f"controller declaration {self.name!r}: {what}", code="bad-controller")

        if not isinstance(self.name, str) or not _NAME.match(self.name):
            raise bad("the name must be ASCII letters, digits and _, not starting with a digit")
        kinds = frozenset([self.kinds] if isinstance(self.kinds, str) else self.kinds)
        if not kinds or not kinds <= ATOM_KINDS:
            raise bad(f"kinds must be some of {', '.join(sorted(ATOM_KINDS))}, got {sorted(kinds)}")
        object.__setattr__(self, "kinds", kinds)
        params = dict(self.params)
        for pname, p in params.items():
            if not isinstance(pname, str) or not _NAME.match(pname):
                raise bad(f"parameter name {pname!r} is not a name a script can write")
            if not isinstance(p, ParamSpec):
                raise bad(f"parameter {pname} is declared by a {type(p).__name__}, not a ParamSpec")
        object.__setattr__(self, "params", params)
        if not callable(self.build):
            raise bad("build must be a function build(req: DesignRequest) -> Design")
        if not isinstance(self.doc, str) or not self.doc.strip():
            raise bad("doc must say in one line what the controller is")
        if not isinstance(self.moves, str) or not self.moves.strip():
            raise bad("moves must say in words which moves (holds, turns...) it makes")
        plants: Any = self.plants
        if plants is not None and not isinstance(plants, PlantRule):
            if isinstance(plants, str):
                plants = (plants,)
            try:
                plants = plants_named(*plants)
            except (TypeError, ParameterError):
                raise bad("plants must be a PlantRule, plant names, or None (every plant)") from None
            object.__setattr__(self, "plants", plants)
        if self.serves is not None and not callable(self.serves):
            raise bad("serves must be a function serves(req) -> None or the reason it cannot")

    def refuses_plant(self, plant: Plant) -> str | None:
        """Why this controller cannot serve ``plant``, or None (its :class:`PlantRule`)."""
        return None if self.plants is None else self.plants.refuses(self.name, plant)

    def refuses(self, req: DesignRequest) -> str | None:
        """Why this controller cannot serve ``req`` (its plant, kind or points), or None."""
        if req.kind not in self.kinds:
            return f"{self.name} serves {', '.join(sorted(self.kinds))} atoms, not {req.kind} atoms"
        why = self.refuses_plant(req.plant)
        if why is not None:
            return why
        if self.serves is not None:
            return self.serves(req)
        return None


def controller(
    name: str,
    *,
    kinds: Iterable[str],
    doc: str,
    moves: str,
    params: Mapping[str, ParamSpec] | None = None,
    plants: PlantRule | Iterable[str] | None = None,
    serves: Callable[[DesignRequest], str | None] | None = None,
) -> Callable[[Callable[[DesignRequest], Design]], ControllerSpec]:
    """Declare a controller from its builder: the decorated function becomes its :class:`ControllerSpec`.

    ::

        @controller("gentle", kinds={"hold"}, doc="...", moves="...",
                    params={"gain": ParamSpec("number", 1.0, "the gain")})
        def GENTLE(req: DesignRequest) -> Design:
            ...

    The declaration is not registered: name it in an entry point of ``dmdl.controllers``, or
    pass it to :func:`register` (which also works as a decorator above this one).
    """

    def declare(build: Callable[[DesignRequest], Design]) -> ControllerSpec:
        rule = plants if plants is None or isinstance(plants, PlantRule) else plants_named(
            *([plants] if isinstance(plants, str) else plants))
        return ControllerSpec(name, frozenset(kinds), dict(params or {}), build, doc, plants=rule, moves=moves,
                              serves=serves)

    return declare


# -- the registry -------------------------------------------------------------------------------

# The built-in controllers, in the order `dmdl controllers` and docs/language.md list them:
# name -> "module:attribute" of its declaration, imported when the controller is first needed.
_BUILTINS: dict[str, str] = {
    "lqr": "dmdl.control.lqr:LQR",
    "dlqr": "dmdl.control.sampled:DLQR",
    "thesis_riccati": "dmdl.control.lqr:THESIS_RICCATI",
    "fla": "dmdl.control.fla:FLA",
    "min_gain": "dmdl.control.mingain:MIN_GAIN",
    "affine": "dmdl.control.affine:AFFINE",
    "swingup": "dmdl.control.swingup:SWINGUP",
    "energy": "dmdl.control.swingup:ENERGY",
    "dumbbell": "dmdl.control.pulses:DUMBBELL",
    "bean": "dmdl.control.pulses:BEAN",
    "circling": "dmdl.control.circling:CIRCLING",
}


@dataclass
class _Entry:
    """One name of the registry: where its declaration comes from, and once loaded, the declaration."""

    name: str
    origin: str  # BUILTIN, "dist version" for an entry point, or the module that registered it
    where: str  # "module:attribute"
    entry_point: Any = None  # an importlib.metadata.EntryPoint, loaded on first use
    spec: ControllerSpec | None = None
    error: ControllerEntryPointError | None = None
    loading: bool = False


_entries: dict[str, _Entry] = {name: _Entry(name, BUILTIN, where) for name, where in _BUILTINS.items()}
_discovered = False
_ignored: list[str] = []  # entry points not taken (a built-in's name, a name taken twice)


def _import(where: str) -> Any:
    import importlib

    module, _, attr = where.partition(":")
    return getattr(importlib.import_module(module), attr)


def _describe(entry: _Entry) -> str:
    if entry.origin == BUILTIN:
        return "a built-in controller of dmdl"
    if entry.entry_point is not None:
        return f"the controller of {entry.origin} ({entry.where})"
    return f"the controller registered by {entry.origin}"


def _discover() -> None:
    """Read the entry points of ``dmdl.controllers`` (once, until :func:`rescan`)."""
    global _discovered
    if _discovered:
        return
    _discovered = True
    from importlib.metadata import entry_points

    try:
        found = list(entry_points(group=ENTRY_POINT_GROUP))
    except Exception as exc:  # noqa: BLE001 - broken metadata of some installed package
        _ignored.append(f"the entry points of group {ENTRY_POINT_GROUP} cannot be read: {type(exc).__name__}: {exc}")
        return

    def dist_of(ep: Any) -> tuple[str, str]:
        dist = getattr(ep, "dist", None)
        return (getattr(dist, "name", None) or "an unnamed distribution", getattr(dist, "version", None) or "?")

    for ep in sorted(found, key=lambda e: (dist_of(e)[0].lower(), e.name)):
        dist, version = dist_of(ep)
        what = f"{dist}'s controller {ep.name!r} ({ep.value}, group {ENTRY_POINT_GROUP})"
        existing = _entries.get(ep.name)
        if existing is not None:
            if existing.entry_point is not None and existing.where == ep.value and \
                    existing.origin.split(" ")[0] == dist:
                continue  # the same distribution seen twice on sys.path
            _ignored.append(f"{what} is refused: {ep.name} is already {_describe(existing)}; "
                            "rename the entry point")
        elif not _NAME.match(ep.name):
            _ignored.append(f"{what} is refused: a script cannot name it (ASCII letters, digits and _)")
        else:
            _entries[ep.name] = _Entry(ep.name, f"{dist} {version}", ep.value, entry_point=ep)


def _reserved(name: str) -> str | None:
    from dmdl.parser.loader import KEYWORDS

    return f"{name} is a reserved word of the language" if name in KEYWORDS else None


def _as_spec(obj: Any) -> ControllerSpec:
    """A declaration from what an entry point or :func:`register` names: a :class:`ControllerSpec`
    or a function of no arguments that returns one."""
    if isinstance(obj, ControllerSpec):
        return obj
    if callable(obj):
        made = obj()
        if isinstance(made, ControllerSpec):
            return made
        raise TypeError(f"{getattr(obj, '__qualname__', obj)!r}() returned {type(made).__name__}, not a ControllerSpec")
    raise TypeError(f"{obj!r} is neither a ControllerSpec nor a function returning one")


def _resolve(entry: _Entry) -> None:
    """Load an entry's declaration (once); a plugin's failure becomes its ``error``."""
    if entry.spec is not None or entry.error is not None or entry.loading:
        return
    if entry.origin == BUILTIN:
        entry.spec = _import(entry.where)  # dmdl's own: a failure here is a bug, not the user's
        return
    where = f"the entry point {entry.name} = {entry.where!r} of {entry.origin} (group {ENTRY_POINT_GROUP})"
    entry.loading = True
    try:
        try:
            obj = entry.entry_point.load()
        except Exception as exc:  # noqa: BLE001 - any failure of third-party code is reported as its fault
            raise ControllerEntryPointError(f"{where} does not load: {type(exc).__name__}: {exc} "
                                            f"(reinstall {entry.origin.split(' ')[0]}, or check its module)") from None
        try:
            s = _as_spec(obj)
        except Exception as exc:  # noqa: BLE001
            raise ControllerEntryPointError(f"{where} is not a controller declaration: {type(exc).__name__}: "
                                            f"{exc}") from None
        if s.name != entry.name:
            raise ControllerEntryPointError(f"{where} declares the controller {s.name!r}: the entry point's name "
                                            f"and the declaration's must agree (rename one)")
        why = _reserved(s.name)
        if why is not None:
            raise ControllerEntryPointError(f"{where} is refused: {why}")
        entry.spec = s
    except ControllerEntryPointError as exc:
        entry.spec, entry.error = None, exc
    finally:
        entry.loading = False


def _ordered() -> list[_Entry]:
    """Every entry: the built-ins in their order, then the others by name."""
    _discover()
    builtin = [e for e in _entries.values() if e.origin == BUILTIN]
    return builtin + sorted((e for e in _entries.values() if e.origin != BUILTIN), key=lambda e: e.name)


def names() -> list[str]:
    """Every controller name: the built-ins, then those of the entry points and :func:`register`
    (an entry point that does not load is still named here; :func:`spec` says why it fails)."""
    return [e.name for e in _ordered()]


def spec(name: str) -> ControllerSpec:
    """The declaration of controller ``name``.

    Raises
    ------
    UnknownNameError
        for a name no controller has (with did-you-mean and the valid names).
    ControllerEntryPointError
        when ``name`` is an entry point of ``dmdl.controllers`` that does not load or does not
        declare a valid controller of that name (naming the distribution and the entry point).
    """
    entry = _entries.get(name) if isinstance(name, str) else None
    if entry is None:
        _discover()
        entry = _entries.get(name) if isinstance(name, str) else None
    if entry is None:
        raise UnknownNameError("controller", str(name), CONTROLLERS)
    _resolve(entry)
    if entry.error is not None:
        raise entry.error.with_traceback(None)
    if entry.spec is None:  # looked up while its own module is being imported
        raise ControllerEntryPointError(f"controller {name} is used while its module is still being imported")
    return entry.spec


def origin(name: str) -> str:
    """Where controller ``name`` comes from: ``"built-in"``, ``"dist version"`` for an entry point,
    or the module that registered it (an :class:`UnknownNameError` for an unknown name)."""
    entry = _entries.get(name)
    if entry is None:
        _discover()
        entry = _entries.get(name)
    if entry is None:
        raise UnknownNameError("controller", str(name), CONTROLLERS)
    return entry.origin


def ignored() -> list[str]:
    """Why entry points of ``dmdl.controllers`` were not taken (a built-in's name, a name taken twice)."""
    _discover()
    return list(_ignored)


def rescan() -> None:
    """Forget the entry points read so far, to read them again on next need (after installing a
    package into the running process).  Controllers given to :func:`register` stay."""
    global _discovered
    for name in [n for n, e in _entries.items() if e.entry_point is not None]:
        del _entries[name]
    _ignored.clear()
    _discovered = False


def register(declaration: ControllerSpec | Callable[[], ControllerSpec], *,
             origin: str | None = None) -> ControllerSpec:
    """Add a controller defined in Python (a :class:`ControllerSpec`, or a function of no arguments
    that returns one); returns the declaration, so it also works as a decorator above
    :func:`controller`.

    A name that is already taken (a built-in, an entry point's, an earlier registration) is
    refused with a :class:`~dmdl.errors.ParameterError` (``controller-collision``); registering
    the same declaration again does nothing.  ``origin`` is what ``dmdl controllers`` shows
    (default: the module of the builder).
    """
    try:
        s = _as_spec(declaration)
    except TypeError as exc:
        raise ParameterError(f"register: {exc}", code="bad-controller") from None
    why = _reserved(s.name)
    if why is not None:
        raise ParameterError(f"controller {s.name!r} cannot be registered: {why}", code="bad-controller")
    _discover()
    existing = _entries.get(s.name)
    if existing is not None:
        if existing.loading and existing.spec is None:
            existing.spec = s  # an entry point's module registering its own declaration as it loads
            return s
        if existing.spec is s:
            return s
        raise ParameterError(f"controller {s.name!r} cannot be registered: {s.name} is already "
                             f"{_describe(existing)}; choose another name", code="controller-collision")
    where = f"{getattr(s.build, '__module__', '?')}:{getattr(s.build, '__qualname__', '?')}"
    _entries[s.name] = _Entry(s.name, origin or getattr(s.build, "__module__", None) or "python", where, spec=s)
    return s


def unregister(name: str) -> None:
    """Remove a controller given to :func:`register` (built-ins and entry points stay)."""
    entry = _entries.get(name)
    if entry is None or entry.origin == BUILTIN or entry.entry_point is not None:
        what = "unknown" if entry is None else _describe(entry)
        raise ParameterError(f"unregister: {name!r} is {what}, not a controller given to register()",
                             code="bad-controller")
    del _entries[name]


class _Registry(Mapping[str, ControllerSpec]):
    """The controllers that can be used, by name, in listing order (built-ins first).

    Iterating loads every entry point; one that does not load is left out (``spec(name)`` says
    why, and so does the checker for a script that names it).  ``name in CONTROLLERS`` and
    ``CONTROLLERS[name]`` of a built-in import nothing but its own module.
    """

    def __getitem__(self, name: str) -> ControllerSpec:
        if not isinstance(name, str):
            raise KeyError(name)
        if name not in _entries:
            _discover()
        entry = _entries.get(name)
        if entry is None:
            raise KeyError(name)
        _resolve(entry)
        if entry.spec is None:
            raise KeyError(name)
        return entry.spec

    def __contains__(self, name: object) -> bool:
        try:
            self[name]  # type: ignore[index]
        except KeyError:
            return False
        return True

    def __iter__(self) -> Iterator[str]:
        for entry in _ordered():
            _resolve(entry)
            if entry.spec is not None:
                yield entry.name

    def __len__(self) -> int:
        return sum(1 for _ in self)

    def __repr__(self) -> str:
        return f"<dmdl controllers: {', '.join(self)}>"


#: every usable controller by name (a read-only view of the registry)
CONTROLLERS: Mapping[str, ControllerSpec] = _Registry()


# -- design -------------------------------------------------------------------------------------


def design(name: str, req: DesignRequest) -> Design:
    """Design controller ``name`` for ``req``; errors are :class:`~dmdl.errors.DmdlError`.

    The request is refused before the builder runs when the controller does not serve its atom
    kind or its plant (``wrong-plant``), when a required parameter is missing, or when a given
    value fails its parameter's ``check`` (``bad-parameter``); the declared defaults fill the
    parameters the script leaves out.
    """
    s = spec(name)
    if req.kind not in s.kinds:
        raise ParameterError(f"controller {name} serves {', '.join(sorted(s.kinds))} atoms, not {req.kind}")
    why = s.refuses_plant(req.plant)
    if why is not None:
        raise ParameterError(why, code="wrong-plant")
    for pname, p in s.params.items():
        if p.required and req.params.get(pname) is None:
            raise ParameterError(f"controller {name} needs the parameter {pname} ({p.doc})")
    params = dict(req.params)
    for pname, p in s.params.items():
        params.setdefault(pname, p.default)
        value = params[pname]
        if p.check is not None and value is not None:
            bad = p.check(value)
            if bad is not None:
                raise ParameterError(f"{pname}: {bad}", code="bad-parameter", param=pname)
    req.params = params
    builtin = origin(s.name) == BUILTIN
    try:
        made = s.build(req)
    except (np.linalg.LinAlgError, ValueError) as exc:
        if isinstance(exc, DmdlError):
            raise
        raise ControlDesignError(f"{name}: design failed: {exc}") from None
    except Exception as exc:
        if builtin or isinstance(exc, DmdlError):
            raise
        # a user's builder: its failure is reported as the design's, naming where it comes from
        raise ControlDesignError(f"{name} ({origin(name)}): design failed: {type(exc).__name__}: {exc}") from None
    if not isinstance(made, Design):
        raise ControlDesignError(f"{name} ({origin(name)}): its builder returned {type(made).__name__}, not a Design")
    return made


def serving(req: DesignRequest) -> list[str]:
    """The controllers that can serve ``req`` (for hints that never send a user in a circle)."""
    return [c.name for c in CONTROLLERS.values() if c.refuses(req) is None]


def at_point(plant: Plant, x: NDArray, name: str) -> bool:
    """Whether state ``x`` is the plant's equilibrium ``name`` (angles wrapped, to 1e-6): for the
    ``serves`` predicates that say where a move may start or end."""
    eq = plant.equilibria.get(name)
    return eq is not None and bool(np.max(np.abs(plant.difference(x, eq))) <= 1e-6)
