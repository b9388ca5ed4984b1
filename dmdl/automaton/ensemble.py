"""Statistical verdicts of a choreography: many perturbed runs and what they say (``dmdl verify``).

A *sample* ``k`` of a verification is one run of the checked plan on the simulated plant with
its own draw of every perturbation: the start's coordinates (``--perturb theta2=5deg``: uniform
within +-5 degrees of the script's start), plant parameters (``--param m2l2=5%``: uniform
within +-5 % of the script's value; the controllers stay designed on the script's plant, the
simulated plant is the perturbed one), sensor noise, and the fixed conditions (input delay,
resolver bits, a tighter actuator bound).  Every draw of sample ``k`` comes from its own seed
stream, ``numpy.random.SeedSequence(seed, spawn_key=(k,))``, so a sample is the same whichever
chunk, process or machine runs it, and ``dmdl run --seed S --sample K`` with the same flags
replays it exactly as a single run (:func:`sample_setup`).

:func:`run_chunk` runs samples ``k0 <= k < k1`` through the batch engine
(:class:`~dmdl.automaton.batch.BatchExecutor`); :func:`verify` spreads chunks over local
processes or a dask.distributed cluster and folds them into a :class:`Verdict`: successes out
of N with a two-sided Clopper-Pearson interval, outcomes by status, fault kind and atom, the
hand-off times, the failing samples.
"""

from __future__ import annotations

__all__ = ["Perturbations", "PerturbationError", "Verdict", "SampleOutcome", "parse_perturb", "parse_param",
           "sample_setup", "sample_setups", "run_chunk", "verify", "clopper_pearson", "ChunkJob", "remember_plan",
           "plan_of", "ClusterError"]

import math
import os
import re
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dmdl.errors import DmdlError, UnknownNameError

#: samples per chunk (one batch engine call): large enough that numpy's per-call cost is spread
#: over many trajectories, small enough that a chunk's records fit in memory and a progress bar moves
DEFAULT_CHUNK = 4000


class PerturbationError(DmdlError, ValueError):
    """A perturbation flag that cannot be applied (an unknown name, a bad width or unit)."""


@dataclass(frozen=True)
class Perturbations:
    """What varies between samples, and the conditions common to all.

    ``starts`` are ``(name, index, width)`` of start coordinates (SI units), ``params``
    ``(name, width, relative)`` of plant parameters (``relative``: the width is a fraction of
    the script's value); ``noise`` the sensor noise's standard deviation, ``delay`` samples of
    input delay, ``quantize`` resolver bits (None: exact angles), ``u_max`` the actuator's bound
    when tighter than the script's (None: the script's).
    """

    starts: tuple[tuple[str, int, float], ...] = ()
    params: tuple[tuple[str, float, bool], ...] = ()
    noise: float = 0.0
    delay: int = 0
    quantize: int | None = None
    u_max: float | None = None

    def describe(self) -> dict[str, Any]:
        return {
            "perturb": {n: w for n, _, w in self.starts},
            "param": {n: (f"{w * 100:g}%" if rel else w) for n, w, rel in self.params},
            "noise": self.noise, "delay": self.delay, "quantize": self.quantize, "u_max": self.u_max,
        }


_WIDTH = re.compile(r"\s*([-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?)\s*(%|[A-Za-z][A-Za-z0-9/^-]*)?\s*")


def _split(text: str, flag: str, example: str) -> tuple[str, str]:
    name, eq, value = text.partition("=")
    if not eq or not name.strip() or not value.strip():
        raise PerturbationError(f"{flag} {text!r}: expected NAME=WIDTH, e.g. {example}")
    return name.strip(), value.strip()


def parse_perturb(text: str, plant: Any) -> tuple[str, int, float]:
    """``NAME=W`` for a start coordinate: ``theta2=5deg``, ``theta2_dot=0.1``, ``x=2cm`` is an
    error (units as in scripts: rad, deg, s, ms, Hz, and their quotients such as rad/s)."""
    from dmdl.parser.units import UnitSyntaxError, parse_unit

    name, value = _split(text, "--perturb", "theta2=5deg")
    names = list(plant.state_names)
    if name not in names:
        raise PerturbationError(str(UnknownNameError(f"state of {plant.name} (--perturb)", name, names)))
    m = _WIDTH.fullmatch(value)
    if m is None or m.group(2) == "%":
        raise PerturbationError(f"--perturb {text!r}: expected a width such as 0.05, 5deg or 0.2rad/s")
    width = float(m.group(1))
    if m.group(2):
        try:
            factor, dim = parse_unit(m.group(2))
        except UnitSyntaxError as exc:
            raise PerturbationError(f"--perturb {text!r}: {exc}") from None
        want = -1 if name.endswith("_dot") else 0  # a rate, or an angle/position
        if dim.time != want:
            what = "a rate (rad/s)" if want == -1 else "an angle (rad, deg) or a plain number"
            raise PerturbationError(f"--perturb {text!r}: {name} is {what}, not {dim.unit() or 'a number'}")
        width *= factor
    if not (math.isfinite(width) and width >= 0):
        raise PerturbationError(f"--perturb {text!r}: the width must be a finite number >= 0")
    return name, names.index(name), width


def parse_param(text: str, plant: Any) -> tuple[str, float, bool]:
    """``NAME=P%`` (a fraction of the script's value) or ``NAME=W`` (absolute) for a plant parameter."""
    name, value = _split(text, "--param", "m2l2=5%")
    names = list(plant.params)
    if name not in names:
        raise PerturbationError(str(UnknownNameError(f"parameter of {plant.name} (--param)", name, names)))
    m = _WIDTH.fullmatch(value)
    if m is None or (m.group(2) not in (None, "%")):
        raise PerturbationError(f"--param {text!r}: expected a width such as 5% or 0.01 (in the parameter's units)")
    width = float(m.group(1))
    rel = m.group(2) == "%"
    if rel:
        width /= 100.0
    if not (math.isfinite(width) and width >= 0):
        raise PerturbationError(f"--param {text!r}: the width must be a finite number >= 0")
    return name, width, rel


def check_perturbations(pert: Perturbations, plant: Any) -> None:
    """Every parameter at both ends of its range makes a valid plant; the bound is positive."""
    for name, w, rel in pert.params:
        base = float(plant.params[name])
        for s in (-1.0, 1.0):
            value = base + s * (w * abs(base) if rel else w)
            try:
                type(plant)(u_max=plant.u_max, **{**plant.params, name: value})
            except DmdlError as exc:
                raise PerturbationError(f"--param {name}: at {value:g} the plant is not valid: {exc}") from None
    if pert.u_max is not None and not (math.isfinite(pert.u_max) and pert.u_max > 0):
        raise PerturbationError(f"--u-max: expected a finite bound > 0, got {pert.u_max}")
    if pert.quantize is not None and not (1 <= pert.quantize <= 32):
        raise PerturbationError(f"--quantize: expected 1 to 32 bits, got {pert.quantize}")
    if pert.delay < 0:
        raise PerturbationError(f"--delay: expected a whole number of samples >= 0, got {pert.delay}")
    if not (math.isfinite(pert.noise) and pert.noise >= 0):
        raise PerturbationError(f"--noise: expected a finite number >= 0, got {pert.noise}")


def _stream(seed: int, k: int, which: int) -> np.random.SeedSequence:
    """One of sample ``k``'s two seed streams: 0 its draws (start, parameters), 1 its sensor
    noise.  These are the children ``SeedSequence(seed, spawn_key=(k,)).spawn(2)[which]``
    (a child's spawn key is its parent's plus its index), made directly: a third of the cost."""
    return np.random.SeedSequence(seed, spawn_key=(k, which))


# numpy's SeedSequence (numpy/random/bit_generator.pyx) and PCG64 seeding (pcg64.h), restated to
# seed the draw streams of a whole chunk at once; tests/test_batch.py holds them to numpy's own
_MASK32, _MASK128 = 0xFFFFFFFF, (1 << 128) - 1
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R = 0xCA01F9DD, 0x4973F715
_PCG_MULT = (2549297995355413924 << 64) + 4865540595714422341  # PCG_DEFAULT_MULTIPLIER_128
_FEW = 64  # below about this many samples one SeedSequence each is cheaper than the arrays' setup


def _words32(v: int) -> list[int]:
    """numpy's ``_int_to_uint32_array``: the 32-bit words of ``v >= 0``, least significant first."""
    out = [v & _MASK32]
    v >>= 32
    while v:
        out.append(v & _MASK32)
        v >>= 32
    return out


def _pcg64_states(seed: int, ks: Sequence[int], which: int) -> list[tuple[int, int]]:
    """``(state, inc)`` of ``PCG64(SeedSequence(seed, spawn_key=(k, which)))`` for every ``k``
    (each below 2**32, ``seed >= 0``), the SeedSequence hashing done on arrays: its multipliers
    run through the same sequence for every entropy, so only the values are per sample."""
    u32 = np.uint32
    run = _words32(seed)
    run += [0] * (4 - len(run))  # a spawn key pads the run entropy to the pool size (numpy 1.19)
    K = len(ks)
    cols = [np.full(K, w, u32) for w in run] + [np.asarray(ks, dtype=np.int64).astype(u32), np.full(K, which, u32)]
    hc = _INIT_A

    def hashmix(v: NDArray) -> NDArray:
        nonlocal hc
        v = v ^ u32(hc)
        hc = (hc * _MULT_A) & _MASK32
        v = v * u32(hc)
        return v ^ (v >> u32(16))

    def mix(x: NDArray, y: NDArray) -> NDArray:
        r = u32(_MIX_L) * x - u32(_MIX_R) * y
        return r ^ (r >> u32(16))

    pool = [hashmix(cols[i]) for i in range(4)]
    for i_src in range(4):
        for i_dst in range(4):
            if i_src != i_dst:
                pool[i_dst] = mix(pool[i_dst], hashmix(pool[i_src]))
    for i_src in range(4, len(cols)):
        for i_dst in range(4):
            pool[i_dst] = mix(pool[i_dst], hashmix(cols[i_src]))
    # generate_state(4, uint64): 8 words, pairs joined little-endian
    hb, out = _INIT_B, []
    for i in range(8):
        v = pool[i % 4] ^ u32(hb)
        hb = (hb * _MULT_B) & _MASK32
        v = v * u32(hb)
        out.append((v ^ (v >> u32(16))).astype(np.uint64))
    w = [(out[2 * j] | (out[2 * j + 1] << np.uint64(32))).tolist() for j in range(4)]
    states = []
    for w0, w1, w2, w3 in zip(*w):
        # pcg_setseq_128_srandom_r: state 0, one step, add the seed, one step
        inc = ((((w2 << 64) | w3) << 1) | 1) & _MASK128
        st = (((inc + ((w0 << 64) | w1)) & _MASK128) * _PCG_MULT + inc) & _MASK128
        states.append((st, inc))
    return states


def _draw_streams(seed: int, ks: Sequence[int]) -> Iterable[np.random.Generator]:
    """Sample ``k``'s draw generator, ``Generator(PCG64(_stream(seed, k, 0)))``, for each ``k``
    in turn: one generator re-seeded for each (draw from it before asking for the next), at a
    sixth of the cost of making each.  A few samples (a single run's one: the arrays' fixed cost
    is then the larger), and samples past 2**32, are made the plain way."""
    fast = len(ks) >= _FEW and seed >= 0 and all(0 <= k <= _MASK32 for k in ks)
    if not fast:
        for k in ks:
            yield np.random.Generator(np.random.PCG64(_stream(seed, k, 0)))
        return
    bg = np.random.PCG64(0)
    gen = np.random.Generator(bg)
    for st, inc in _pcg64_states(seed, ks, 0):
        bg.state = {"bit_generator": "PCG64", "state": {"state": st, "inc": inc}, "has_uint32": 0, "uinteger": 0}
        yield gen


def sample_setup(plan: Any, pert: Perturbations, seed: int,
                 k: int) -> tuple[NDArray, Any, np.random.Generator | None]:
    """Sample ``k``'s start state, simulated plant and sensor-noise generator (None without
    noise: a generator is made only for a stream that is drawn from)."""
    return sample_setups(plan, pert, seed, [k])[0]


def sample_setups(plan: Any, pert: Perturbations, seed: int,
                  ks: Sequence[int]) -> list[tuple[NDArray, Any, np.random.Generator | None]]:
    """:func:`sample_setup` for each sample of ``ks`` (a chunk's, seeded together)."""
    draws = iter(_draw_streams(seed, ks)) if (pert.starts or pert.params) else None
    out = []
    for k in ks:
        x0 = np.array(plan.x0, dtype=float)
        plant = plan.plant
        if draws is not None:
            g = next(draws)
            for _, i, w in pert.starts:
                x0[i] += g.uniform(-w, w)
            if pert.params:
                values = dict(plant.params)
                for name, w, rel in pert.params:
                    base = float(plant.params[name])
                    width = w * abs(base) if rel else w
                    values[name] = base + g.uniform(-width, width)
                plant = type(plant)(u_max=plant.u_max, **values)
        noise = np.random.Generator(np.random.PCG64(_stream(seed, k, 1))) if pert.noise > 0 else None
        out.append((x0, plant, noise))
    return out


@dataclass(frozen=True)
class SampleOutcome:
    """How sample ``sample`` ended: ``status``; for a fault its ``fault`` kind and ``atom``;
    ``t`` the run time it ended; ``handoff`` the time of its first transition on a region
    guard (``in roa(...)``), if any."""

    sample: int
    status: str
    fault: str | None
    atom: str | None
    t: float
    handoff: float | None


@dataclass(frozen=True)
class ChunkJob:
    """What a worker needs to run samples ``k0 <= k < k1`` (plain data: it crosses processes
    and machines): the script's text and name, the perturbations and the seed."""

    source: str
    filename: str
    pert: Perturbations
    seed: int
    k0: int
    k1: int
    native: bool | None = None


@dataclass
class ChunkResult:
    outcomes: list[SampleOutcome]
    fallbacks: dict[str, str]
    integrator: str


_PLANS: dict[tuple[str, str, int], Any] = {}


def plan_of(source: str, filename: str, delay: int) -> Any:
    """The checked plan of a script's text (once per process); a rejected script raises."""
    key = (source, filename, delay)
    plan = _PLANS.get(key)
    if plan is None:
        from dmdl.checker import check_bytes

        res = check_bytes(source, filename, delay_samples=delay)
        if not res.ok or res.plan is None:
            raise PerturbationError(f"{filename}: rejected by the checker or has no run line")
        plan = _PLANS[key] = res.plan
    return plan


def remember_plan(source: str, filename: str, delay: int, plan: Any) -> None:
    """Keep a plan the caller has checked (the CLI), so that :func:`plan_of` does not check again."""
    _PLANS[(source, filename, delay)] = plan


def _handoff(trs: Sequence[dict[str, Any]]) -> float | None:
    for tr in trs:
        if "roa" in tr["guard"]:
            return float(tr["t"])
    return None


def run_chunk(job: ChunkJob) -> ChunkResult:
    """Run samples ``job.k0`` to ``job.k1 - 1`` in one batch (in this process)."""
    from dmdl.automaton.batch import BatchExecutor, Sensor
    from dmdl.plants.batch import row_constants

    plan = plan_of(job.source, job.filename, job.pert.delay)
    pert = job.pert
    ks = range(job.k0, job.k1)
    setups = sample_setups(plan, pert, job.seed, ks)
    x0 = np.array([s[0] for s in setups])
    constants = row_constants([s[1] for s in setups]) if pert.params else None
    rngs = [s[2] for s in setups] if pert.noise > 0 else None
    res = BatchExecutor(plan, len(ks), x0=x0, constants=constants, sensor=Sensor(pert.noise, pert.quantize),
                        noise_rngs=rngs, delay=pert.delay, actuator_u_max=pert.u_max, native=job.native).run()
    outs = []
    for i, k in enumerate(ks):
        f = res.fault[i]
        cut = res.cut[i]
        outs.append(SampleOutcome(k, res.status[i], f["kind"] if f else None,
                                  f["atom"] if f else (cut["atom"] if cut else None),
                                  float(res.duration_s[i]), _handoff(res.transitions[i])))
    return ChunkResult(outs, res.fallbacks, res.integrator)


def clopper_pearson(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The two-sided Clopper-Pearson interval of a binomial proportion (exact, conservative):
    the quantiles of Beta distributions, through the inverse of the regularised incomplete beta
    function: ``scipy.stats.beta.ppf``'s quantile (equal to the bit on 20 000 cases tried)
    without the second it takes to import scipy.stats, a third of 10^4 swing-ups' wall time."""
    from scipy.special import betaincinv

    a = 1.0 - confidence
    lo = 0.0 if successes == 0 else float(betaincinv(successes, n - successes + 1, a / 2))
    hi = 1.0 if successes == n else float(betaincinv(successes + 1, n - successes, 1 - a / 2))
    return lo, hi


@dataclass
class Verdict:
    """The statistical verdict of a verification (docs/verify.md has the JSON schema)."""

    script: str
    samples: int
    successes: int
    probability: float
    interval: tuple[float, float]
    confidence: float
    outcomes: dict[str, int]
    failures: list[dict[str, Any]]
    handoff: dict[str, Any]
    seed: int
    wall_s: float
    trajectories_per_s: float
    perturbations: dict[str, Any]
    partial: bool = False
    requested: int = 0
    fallbacks: dict[str, str] = field(default_factory=dict)
    integrator: str = ""
    workers: int = 1
    engine: str = "local"
    #: every sample run and whether it completed, by sample (``failures`` keeps only the first
    #: 1000); for the pictures, not the JSON
    ran: tuple[tuple[int, bool], ...] = field(default=(), repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(replace(self, ran=()))  # not 10^5 pairs through asdict's deep copy
        d.pop("ran")
        d["interval"] = list(self.interval)
        return d


def _outcome_key(o: SampleOutcome) -> str:
    if o.status == "completed":
        return "completed"
    return "/".join(x for x in (o.status, o.fault, o.atom) if x)


def fold(script: str, outcomes: Iterable[SampleOutcome], *, requested: int, seed: int, wall_s: float,
         pert: Perturbations, partial: bool, fallbacks: dict[str, str], integrator: str, workers: int,
         engine: str, confidence: float = 0.95, max_failures: int = 1000) -> Verdict:
    """The verdict of the outcomes gathered (sorted by sample)."""
    outs = sorted(outcomes, key=lambda o: o.sample)
    n = len(outs)
    ok = sum(o.status == "completed" for o in outs)
    lo, hi = clopper_pearson(ok, n, confidence) if n else (0.0, 1.0)
    groups = Counter(_outcome_key(o) for o in outs)
    fails = [{"sample": o.sample, "status": o.status, "fault": o.fault, "atom": o.atom, "t": round(o.t, 9)}
             for o in outs if o.status != "completed"]
    hand = np.array([o.handoff for o in outs if o.handoff is not None and o.status == "completed"])
    handoff: dict[str, Any] = {"n": int(hand.size)}
    if hand.size:
        handoff.update(median=float(np.median(hand)), p5=float(np.percentile(hand, 5)),
                       p95=float(np.percentile(hand, 95)))
    return Verdict(script=script, samples=n, successes=ok, probability=ok / n if n else float("nan"),
                   interval=(lo, hi), confidence=confidence, outcomes=dict(sorted(groups.items())),
                   failures=fails[:max_failures], handoff=handoff, seed=seed, wall_s=wall_s,
                   trajectories_per_s=n / wall_s if wall_s > 0 else float("inf"), perturbations=pert.describe(),
                   partial=partial, requested=requested, fallbacks=fallbacks, integrator=integrator,
                   workers=workers, engine=engine,
                   ran=tuple((o.sample, o.status == "completed") for o in outs))


def balanced_chunk(samples: int, workers: int) -> int:
    """Samples per chunk: at most DEFAULT_CHUNK, and as many chunks as a whole multiple of the
    workers, all of nearly one size, so that no worker is left with the last chunk alone
    (10^4 samples on 2 workers: 4 chunks of 2500, not 4000, 4000 and 2000)."""
    w = max(1, workers)
    rounds = math.ceil(samples / (w * DEFAULT_CHUNK))
    return max(1, math.ceil(samples / (w * max(1, rounds))))


def _jobs(source: str, filename: str, pert: Perturbations, seed: int, n: int, chunk: int,
          native: bool | None) -> list[ChunkJob]:
    return [ChunkJob(source, filename, pert, seed, k, min(k + chunk, n), native) for k in range(0, n, chunk)]


def _worker_init() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it returns the verdict so far


def cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def verify(source: str, filename: str, pert: Perturbations, samples: int, *, seed: int = 0,
           workers: int | None = None, chunk: int | None = None, dask: str | None = None,
           on_chunk: Callable[[int], None] | None = None, native: bool | None = None,
           confidence: float = 0.95) -> Verdict:
    """Run ``samples`` samples and fold them into a verdict.

    ``workers`` local processes (default: every core; 1 runs in this process), or the
    dask.distributed scheduler at ``dask``.  ``on_chunk(n)`` is called as chunks finish with
    the number of samples done.  Ctrl-C (KeyboardInterrupt) ends the run early: the verdict of
    the chunks finished, ``partial=True``.
    """
    if samples <= 0:
        raise PerturbationError(f"--samples: expected a number of samples >= 1, got {samples}")
    plan_of(source, filename, pert.delay)  # rejected scripts fail here, before any worker starts
    workers = cpu_count() if workers is None else max(1, int(workers))
    if chunk is None:
        chunk = balanced_chunk(samples, workers)
    jobs = _jobs(source, filename, pert, seed, samples, chunk, native)
    outcomes: list[SampleOutcome] = []
    fallbacks: dict[str, str] = {}
    integrator = ""
    partial = False
    t0 = time.perf_counter()

    def take(r: ChunkResult) -> None:
        nonlocal integrator
        outcomes.extend(r.outcomes)
        fallbacks.update(r.fallbacks)
        integrator = integrator or r.integrator
        if on_chunk is not None:
            on_chunk(len(r.outcomes))

    engine = "local"
    if dask is not None:
        engine = "dask"
        partial = _run_dask(dask, jobs, take)
    elif workers == 1 or len(jobs) == 1:
        workers = 1
        try:
            for job in jobs:
                take(run_chunk(job))
        except KeyboardInterrupt:
            partial = True
    else:
        partial = _run_local(jobs, workers, take)
    wall = time.perf_counter() - t0
    return fold(filename, outcomes, requested=samples, seed=seed, wall_s=wall, pert=pert, partial=partial,
                fallbacks=fallbacks, integrator=integrator, workers=workers, engine=engine, confidence=confidence)


def _run_local(jobs: list[ChunkJob], workers: int, take: Callable[[ChunkResult], None]) -> bool:
    import concurrent.futures as cf
    import multiprocessing as mp

    # fork: the workers inherit the checked plan (plan_of's cache) and need not check again
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
    pool = cf.ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx, initializer=_worker_init)
    futures = [pool.submit(run_chunk, job) for job in jobs]
    try:
        for fut in cf.as_completed(futures):
            take(fut.result())
    except KeyboardInterrupt:
        # the chunks running are dropped (their samples are not in the verdict), the rest cancelled
        workers_alive = list((getattr(pool, "_processes", None) or {}).values())
        for f in futures:
            f.cancel()
        pool.shutdown(wait=False, cancel_futures=True)
        for p in workers_alive:
            p.terminate()
        return True
    pool.shutdown()
    return False


class ClusterError(DmdlError, ConnectionError):
    """The dask scheduler cannot be reached, or dask.distributed is not installed."""


def _run_dask(address: str, jobs: list[ChunkJob], take: Callable[[ChunkResult], None]) -> bool:
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise ClusterError("--dask needs dask.distributed: pip install 'dmdl[cluster]'") from None
    try:
        client = Client(address, timeout="5s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(f"--dask {address}: cannot reach the scheduler ({exc})") from None
    futures = []
    try:
        futures = client.map(run_chunk, jobs, pure=False)
        for fut in as_completed(futures):
            take(fut.result())
        return False
    except KeyboardInterrupt:
        client.cancel(futures)
        return True
    finally:
        client.close()
