"""The rig emulator's physics: the plant integrated in real time under the motor driver's law.

:class:`EmulatedPlant` is one of the three parts of :class:`~dmdl.io.emulator.RigEmulator`
(with the protocol state machine, :mod:`dmdl.io.emu_device`, and the link,
:mod:`dmdl.io.emu_link`).  It knows nothing of frames or bytes: it keeps the plant's state and
time, moves them on under the present law (``advance``), integrates ahead while the device is
idle (``prefetch``), and says what the board measures (``measure``).

* **Dynamics.**  Between changes of the law the plant ``xdot = f(x, u)`` is integrated under the
  held input with the simulated backend's error-controlled DOP853 (``rtol = 1e-9``; compiled, as
  :class:`~dmdl.plants.integrate.NativeIntegrator`, when the C extension is built and the plant
  has a C model), and with ``scipy.integrate.solve_ivp`` (RK45, ``rtol = 1e-9``) while the
  braking servo below makes ``u`` depend on the state.  A multi-input plant gets ``u`` on its
  first input and 0 on the others.  Angles are not wrapped inside the simulation.
* **The law.**  Driving (the board armed), the motor follows the commanded acceleration, held.
  Braking (disarmed), a velocity servo ``u = clip(-theta1_dot / (tau b), -u_max, u_max)`` with
  ``tau = 0.05 s`` (:data:`BRAKE_TAU`) and ``b = d(theta1_ddot)/du`` (1 on every motor-driven model
  of the thesis) decelerates at most at ``u_max`` and then holds ``theta1_dot = 0``; plants
  without a motor velocity get ``u = 0``.
* **What is measured**: the *motor* is the state ``theta1`` (or ``theta`` for the double
  integrator), its velocity ``theta1_dot`` (or, when the model has no velocity state, the rate
  ``f(x, u)`` of the motor angle); the *channels* are every other angle state, in state order,
  as counts ``round(2^bits angle / 2 pi)`` wrapped to ``[0, 2^bits)``
  (:func:`dmdl.io.protocol.angle_to_counts`).
"""

from __future__ import annotations

__all__ = ["EmulatedPlant", "Segment", "BRAKE_TAU"]

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import solve_ivp

from dmdl.errors import DmdlError, ParameterError, ShapeError
from dmdl.io.protocol import MAX_CHANNELS, angle_to_counts
from dmdl.plants import Plant
from dmdl.plants.integrate import NativeIntegrator, SampleIntegrator

FloatArray = NDArray[np.float64]

BRAKE_TAU = 0.05
"""Time constant (s) of the disarmed motor's velocity servo (bring to rest, then hold)."""

_RTOL, _ATOL = 1e-9, 1e-10


@dataclass
class Segment:
    """The plant integrated from ``t0`` to ``t1`` under one control law: the end state, and the
    states in between on demand (``at``, built at its first use: most segments never need it)."""

    t0: float
    t1: float
    x1: FloatArray
    _dense: Callable[[], Callable[[float], FloatArray]] | None = None
    _at: Callable[[float], FloatArray] | None = None

    def at(self, t: float) -> FloatArray:
        if self._at is None:
            if self._dense is None:
                raise ValueError("this segment kept no dense output")
            self._at = self._dense()
        return np.asarray(self._at(t), dtype=float)


class EmulatedPlant:
    """The plant of an emulated rig, with its motor driver (see the module docstring).

    Parameters
    ----------
    plant : the catalogue plant simulated.
    initial_state : a state vector or an equilibrium's name (None: ``"down"`` or ``"down_down"``
        if the plant has one, else its first equilibrium, else zeros).
    u_max : the driver's bound, which also limits the braking servo.
    log : where a failed integration is reported (the emulator's event log).

    Attributes
    ----------
    t : the time (``time.monotonic`` seconds) the state is at.
    driving, u_cmd : the law: driving at the commanded acceleration ``u_cmd``, or braking.
    motor_state : the state the board reads as the motor angle, or None.
    channel_names : the states sent as link counts.
    """

    def __init__(self, plant: Plant, initial_state: ArrayLike | str | None, *, u_max: float,
                 log: Callable[[str], None]) -> None:
        self.plant = plant
        self.u_max = u_max
        self._log = log
        names = plant.state_names
        motor = "theta1" if "theta1" in names else ("theta" if "theta" in names else None)
        self.motor_state: str | None = motor
        self._i_motor = names.index(motor) if motor else None
        vel = f"{motor}_dot" if motor else None
        self._i_vel = names.index(vel) if vel and vel in names else None
        self.channel_names: tuple[str, ...] = tuple(s for s in names if s in plant.angles and s != motor)
        if len(self.channel_names) > MAX_CHANNELS:
            raise ParameterError(
                f"rig emulator: a SAMPLE carries at most {MAX_CHANNELS} channels, {plant.name} has "
                f"{len(self.channel_names)}"
            )
        self._i_channels = [names.index(s) for s in self.channel_names]
        self.x0 = self._initial(initial_state)
        # Gain of the input on the motor's acceleration, for the disarmed velocity servo.
        self._brake_gain = 0.0
        if self._i_vel is not None:
            _, B = plant.linearize(self.x0, np.zeros(plant.n_inputs))
            gain = float(B[self._i_vel, 0])
            self._brake_gain = gain if abs(gain) > 1e-9 else 0.0
        self.x: FloatArray = self.x0.copy()
        self.t = 0.0
        self.driving = False
        self.u_cmd = 0.0
        self._seg: Segment | None = None  # integrated ahead of the plant's time (see prefetch)
        # the held-input integrator: one step size carried from segment to segment, as in the
        # simulated backend; compiled when the extension is built and the plant has a C model
        self._held: NativeIntegrator | SampleIntegrator = (
            NativeIntegrator.for_plant(plant, rtol=_RTOL, atol=_ATOL)
            or SampleIntegrator(plant.rhs(), rtol=_RTOL, atol=_ATOL))

    def _initial(self, initial_state: ArrayLike | str | None) -> FloatArray:
        p = self.plant
        if initial_state is None:
            # Hanging at rest, as a rig is when powered up: "down" (or "down_down"), else the
            # first equilibrium, else the origin.
            eq = p.equilibria
            for key in ("down", "down_down"):
                if key in eq:
                    return eq[key]
            return next(iter(eq.values())) if eq else np.zeros(p.n_states)
        if isinstance(initial_state, str):
            return p.equilibrium(initial_state)
        try:
            x = np.asarray(initial_state, dtype=float)
        except (TypeError, ValueError):
            raise ParameterError(f"rig emulator initial_state: expected numbers, got {initial_state!r}") from None
        if x.shape != (p.n_states,):
            raise ShapeError(
                f"rig emulator initial_state of {p.name}: expected shape ({p.n_states},) "
                f"({', '.join(p.state_names)}), got {x.shape}"
            )
        if not np.all(np.isfinite(x)):
            raise ParameterError(f"rig emulator initial_state: expected finite values, got {x.tolist()}")
        return x.copy()

    @property
    def state(self) -> FloatArray:
        """The plant's state at :attr:`t` (a copy)."""
        return np.array(self.x, dtype=float)

    def start_clock(self, t: float) -> None:
        """Put the plant's time at ``t`` (the emulator's start), its state as it is."""
        self.t = t
        self._seg = None

    # -- the law ---------------------------------------------------------------------------

    def set_law(self, driving: bool, u_cmd: float) -> None:
        """From the plant's present time on: drive at ``u_cmd`` (already clamped by the device),
        or brake.  Call :meth:`advance` to the time of the change first."""
        self.driving = driving
        self.u_cmd = u_cmd
        self._seg = None  # integrated under the old law

    def control(self, x: FloatArray) -> FloatArray:
        """The input the motor gets at state ``x`` under the present law."""
        u = np.zeros(self.plant.n_inputs)
        if self.driving:
            u[0] = self.u_cmd
        elif self._brake_gain and self._i_vel is not None:
            u[0] = min(self.u_max, max(-self.u_max, -x[self._i_vel] / (BRAKE_TAU * self._brake_gain)))
        return u

    def law_is_held(self) -> bool:
        """True when ``u`` is constant between changes (driving, or no servo to run braking)."""
        return self.driving or not (self._brake_gain and self._i_vel is not None)

    # -- integration -----------------------------------------------------------------------

    def solve(self, t_end: float, dense: bool) -> Segment | None:
        """The plant from its state and time to ``t_end`` under the present law (None: failed)."""
        t0, x0 = self.t, self.x
        if self.law_is_held():
            u = self.control(x0)
            held = self._held
            try:
                x1 = held.advance(t0, x0, t_end, u, keep=dense)
            except (DmdlError, ValueError, FloatingPointError):
                return None
            if not np.all(np.isfinite(x1)):
                return None
            # the dense output is the integrator's last interval: valid while this segment is
            # self._seg, since nothing is integrated until the segment has been dropped
            return Segment(t0, t_end, np.array(x1, dtype=float), (lambda: held.dense(u)) if dense else None)
        f, ctrl = self.plant.f, self.control
        try:
            sol = solve_ivp(
                lambda _t, y: f(y, ctrl(y)), (self.t, t_end), self.x,
                method="RK45", rtol=_RTOL, atol=_ATOL, dense_output=dense,
            )
        except (DmdlError, ValueError, FloatingPointError):
            return None
        if not sol.success or not np.all(np.isfinite(sol.y[:, -1])):
            return None
        return Segment(float(sol.t[0]), float(sol.t[-1]), np.array(sol.y[:, -1], dtype=float),
                       (lambda: sol.sol) if dense else None)

    def prefetch(self, t_next: float) -> None:
        """Integrate ahead to ``t_next`` (the next tick) while idle, so that the tick's SAMPLE goes
        out at once.  The segment stays valid while the law is unchanged; a change in between
        reads the state off it (:meth:`advance`) and then drops it (:meth:`set_law`)."""
        if self._seg is None and t_next > self.t:
            self._seg = self.solve(t_next, dense=True)

    def advance(self, t: float) -> None:
        """Move the plant from its time to ``t`` under the present law."""
        if t <= self.t:
            return
        seg = self._seg
        x1: FloatArray | None
        if seg is not None and seg.t0 <= self.t and t <= seg.t1:
            x1 = seg.x1 if t == seg.t1 else seg.at(t)
        else:
            self._seg = None
            sol = self.solve(t, dense=False)
            x1 = None if sol is None else sol.x1
        if x1 is not None:
            self.x = np.array(x1, dtype=float)
        else:
            self._log(f"plant integration failed over {t - self.t:.4f} s; state held")
        self.t = t

    # -- measurement -----------------------------------------------------------------------

    def measure(self, adc_bits: int) -> tuple[float, float, tuple[int, ...]]:
        """What the board reads now: motor angle (rad), motor velocity (rad/s), link counts."""
        x = self.x
        if self._i_motor is not None:
            angle = float(x[self._i_motor])
            if self._i_vel is not None:
                velocity = float(x[self._i_vel])
            else:
                velocity = float(self.plant.f(x, self.control(x))[self._i_motor])
        else:
            angle = velocity = 0.0
        counts = tuple(angle_to_counts(float(x[i]), adc_bits) for i in self._i_channels)
        return angle, velocity, counts
