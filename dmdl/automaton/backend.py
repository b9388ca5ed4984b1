"""The one interface every plant backend implements, and the one place a backend is chosen.

A *backend* is what the :class:`~dmdl.automaton.executor.Executor` drives: a plant sampled at
``rate_hz`` with the input held between samples.  Two implement :class:`Backend` today:

- :class:`~dmdl.plants.sim.SimBackend`, the embedded model, integrated with error control;
- :class:`~dmdl.io.rig.RigBackend`, a rig over the rig protocol v1 (docs/rig.md), including the
  in-process emulator ``emu://PLANT?...`` (:mod:`dmdl.io.protocol_emu`).

What a backend can do beyond the common core is declared, not probed: :attr:`Backend.capabilities`
is a :class:`Capabilities` record, and the executor reads it once when it is made.

The life of a backend::

    t, x = backend.start(x0)            # the first measured sample
    t, x = backend.step(u)              # one sample period with u held, the next sample
    backend.send_command(u)             # ... or the same in two halves: u goes out now,
    t, x = backend.await_sample()       #     the next sample is waited for later
    backend.safe_stop()                 # the plant's safe behaviour, the backend kept open
    backend.resume()                    # leave it (a rig re-arms: its first armed sample)
    backend.stop()                      # the end: safe, closed, idempotent, never raises

:func:`open_backend` turns a ``--device`` value (a device path or a URL, or None for the
simulation) into a backend, for ``dmdl run`` and ``dmdl repl`` alike;
:func:`device_capabilities` says what that backend will be able to do before it is made (the
checker needs its input delay before there is a plan).
"""

from __future__ import annotations

__all__ = ["Backend", "Capabilities", "CapabilityError", "open_backend", "device_capabilities"]

from abc import abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from numpy.typing import ArrayLike, NDArray

from dmdl.errors import DmdlError, ParameterError

if TYPE_CHECKING:
    from dmdl.automaton.plan import Plan
    from dmdl.plants.base import Plant


@dataclass(frozen=True)
class Capabilities:
    """What a backend can do beyond :class:`Backend`'s common core.

    Attributes
    ----------
    kind : "simulated" or "rig": what summaries and prompts call the backend.
    can_locate : :meth:`Backend.dense` and :meth:`Backend.rewind` work, so a guard that fires
        at a sample can be located in continuous time between the samples (the simulation).
    realtime : the backend runs on its own clock (a rig's board samples on its timer): the
        executor never paces it by the wall clock, whatever ``realtime=`` it was given.
    split_step : :meth:`Backend.send_command` puts the input on its way at once and
        :meth:`Backend.await_sample` waits for the next sample; the executor sends first and
        logs while the sample is on its way (on a rig, a slow disk cannot delay the COMMAND).
        Otherwise the executor logs, then calls :meth:`Backend.step`.
    input_delay_samples : samples between a measurement and the input computed from it taking
        effect, as the checker verifies the holds (``dmdl check --delay``).
    link : :meth:`Backend.link_stats` reports a link (latency, frame errors); else it is None.
    """

    kind: str
    can_locate: bool
    realtime: bool
    split_step: bool
    input_delay_samples: int
    link: bool


class CapabilityError(DmdlError, NotImplementedError):
    """A backend was asked for something its :class:`Capabilities` say it cannot do."""


@runtime_checkable
class Backend(Protocol):
    """What the executor drives: a plant sampled at ``rate_hz``, the input held between samples.

    Implementations subclass this class explicitly (:class:`~dmdl.plants.sim.SimBackend`,
    :class:`~dmdl.io.rig.RigBackend`); any object with these members works as well (it is a
    :class:`typing.Protocol`).  Times are the backend's own clock in seconds (a rig's board
    clock starts anywhere: the executor counts run time from the first sample).  States are the
    plant's state vectors, as measured.
    """

    plant: Plant
    rate_hz: float

    @property
    @abstractmethod
    def capabilities(self) -> Capabilities:
        """What this backend can do (read once by the executor when it is made)."""

    @abstractmethod
    def start(self, x0: NDArray) -> tuple[float, NDArray]:
        """Begin: the first measured sample ``(t, x)``.  ``x0`` is where the script starts the
        plant; a simulation starts there, a rig measures where it is."""

    @abstractmethod
    def step(self, u: NDArray) -> tuple[float, NDArray]:
        """Hold ``u`` (saturated to the backend's bound) for one sample period; the next sample."""

    @abstractmethod
    def send_command(self, u: ArrayLike) -> None:
        """The first half of :meth:`step`: put ``u`` on its way now."""

    @abstractmethod
    def await_sample(self) -> tuple[float, NDArray]:
        """The second half of :meth:`step`: the next sample, under the input last sent."""

    @abstractmethod
    def safe_stop(self) -> None:
        """The plant's safe behaviour now, the backend kept open (u = 0 in simulation, DISARM on
        a rig).  Until :meth:`resume`, inputs are ignored and steps read the plant left to its
        safe behaviour.  Idempotent; never raises."""

    @abstractmethod
    def resume(self) -> tuple[float, NDArray] | None:
        """Leave a :meth:`safe_stop`: inputs act again from the next step.  A new measurement
        ``(t, x)`` when resuming took one (a rig re-armed: its first armed sample), else None.
        None also when the backend was not safe-stopped."""

    @abstractmethod
    def stop(self) -> None:
        """The end: the plant's safe behaviour and the backend closed.  Idempotent; never raises
        (it runs in ``finally`` blocks and on Ctrl-C)."""

    @abstractmethod
    def link_stats(self) -> dict[str, Any] | None:
        """The link's statistics (:attr:`Capabilities.link`), else None."""

    @abstractmethod
    def dense(self) -> Callable[[float], NDArray]:
        """The continuous state over the last sample interval, as a function of the backend's
        time.  Only with :attr:`Capabilities.can_locate`; else :class:`CapabilityError`."""

    @abstractmethod
    def rewind(self, t: float, x: NDArray) -> None:
        """Restart the plant at ``(t, x)`` within the last sample interval (a mode starting at a
        located time).  Only with :attr:`Capabilities.can_locate`; else :class:`CapabilityError`."""


def device_capabilities(device: str | None) -> Capabilities:
    """The capabilities of the backend :func:`open_backend` makes for ``device``, without making it.

    ``dmdl run`` needs the input delay before it has a plan: the checker verifies the holds with it.
    """
    if device is None:
        from dmdl.plants.sim import SimBackend

        return SimBackend.CAPABILITIES
    from dmdl.io.rig import RigBackend

    return RigBackend.CAPABILITIES


def open_backend(
    device: str | None,
    plan: Plan,
    *,
    baud: int = 115200,
    offsets: Sequence[str] = (),
    noise: float = 0.0,
    seed: Any = None,
    plant: Plant | None = None,
    quantize_bits: int | None = None,
    delay_samples: int = 0,
    u_max: float | None = None,
) -> Backend:
    """The backend for ``device``, ready to :meth:`~Backend.start`: the one place a backend is chosen.

    Parameters
    ----------
    device : None for the simulated plant; else a rig's link: a device path (``/dev/ttyACM0``,
        ``COM3``), ``socket://host:port``, ``rfc2217://host:port``, the in-process emulator
        ``emu://PLANT?option=value&...`` (docs/rig.md), or any URL pyserial has a handler for.
    plan : the checked plan: its plant, rate and input bound.
    baud : the serial speed of a rig's link.
    offsets : a rig's calibration, ``NAME=ANGLE`` texts (:func:`dmdl.io.rig.parse_offsets`).
    noise, seed : the simulation's measurement noise and its seed or generator (not used on a rig).
    plant, quantize_bits, delay_samples, u_max : the simulation's conditions (``dmdl verify``'s,
        simulation only): the simulated plant when it differs from the plan's (perturbed
        parameters), a resolver's bits, samples of input delay, an actuator bound tighter than
        the script's.

    A rig is opened here (HELLO/INFO, checked against the plan, nothing armed), so a link that
    does not answer or a board that does not fit the script is an error before anything moves.

    Raises
    ------
    LinkError
        (a :class:`~dmdl.errors.DmdlError` and an ``OSError``) for a URL no handler knows, a
        malformed URL, a port that cannot be opened or a board that does not answer.
    ParameterError
        For offsets given without a device, bad offsets, or a board that does not fit the script
        (rate, ``u_max``, channels, watchdog: "(not armed)").
    """
    if device is None:
        if offsets:
            raise ParameterError("calibration offsets are for a rig's encoders: they need a device")
        from dmdl.plants.sim import SimBackend

        import numpy as np

        bound = plan.u_max if u_max is None else np.minimum(plan.u_max, u_max)
        return SimBackend(plant or plan.plant, plan.rate_hz, u_max=bound, noise=noise, seed=seed,
                          quantize_bits=quantize_bits, delay_samples=delay_samples)
    if plant is not None or quantize_bits is not None or delay_samples or u_max is not None:
        raise ParameterError("--sample, --param, --delay, --quantize and --u-max are conditions of the simulated "
                             "plant: not with --device")
    from dmdl.io.rig import RigBackend, parse_offsets

    rig = RigBackend(device, plan.plant, baud=baud, rate_hz=plan.rate_hz, u_max=float(plan.u_max[0]),
                     offsets=parse_offsets(offsets, plan.plant))
    rig.open()  # stops (closes the port) itself when the handshake or the checks fail
    return rig
