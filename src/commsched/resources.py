"""What a run needs, estimated before anything is allocated, and what this machine has.

:func:`estimate` reads a scenario (sizes, which arrays are per system and which are shared,
the policies and their criterion) and adds up the arrays the run will hold at its peak: the
plant's model, the engine's state and statistics, the simulation criterion's own simulation
and the files it writes. It allocates nothing, so a fleet of 1e9 systems is estimated in
microseconds. The time is the run's system-steps (the criterion's included) divided by a
rate: the one measured by the last run on this machine (:func:`record_rate`, kept in a small
file in the user's cache folder), else a cautious default. :func:`check` refuses a run that
cannot fit in the memory available (:func:`available_memory`).

The estimate models what :func:`commsched.simulate` and :meth:`SimulationResult.save`
allocate for a linear fleet; for other plants (the cart-poles) it counts the engine's arrays
and leaves the plant's own memory out (``plant_estimated`` is False).
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._fast.driver import _GROUP_BYTES, _MAX_GROUPS
from ._fast.layout import CHUNK_SYSTEMS, SMALL_FLEET
from .criteria import criterion_runs, reduced_fleet
from .detection import CHUNK_SLOTS, REGION_SYSTEMS, DetectionSettings
from .engine import numpy_forced
from .errors import ConfigError
from .experiments.config import GaussianNoise, MatricesDynamics, RandomUniformDynamics
from .experiments.scenario import build_policies
from .pipeline import compiled_pays_off
from .policies.adaptive import Adaptive
from .policies.base import detects_changes, reacts_in_python

__all__ = ["Estimate", "ResourceError", "available_memory", "check", "estimate",
           "format_bytes", "measured_rate", "rate_key", "record_rate"]

#: The interpreter with numpy, numba, pandas and matplotlib loaded (peak RSS, measured).
BASE_BYTES = 300 << 20
#: System-steps per second assumed until a run on this machine has measured its own:
#: about half of what the benchmarks measure on the 2-core development machine.
DEFAULT_RATES = {"numba": 3e7, "numpy": 4e6}
#: Bytes per row of a per-system time series in pandas and while Parquet writes it.
PER_SYSTEM_ROW_BYTES = 160
#: Bytes per system and phase of ``advise``'s report (Python records, their JSON-ready copy
#: and the JSON text: measured 2.3 GB for 1e6 systems).
REPORT_ROW_BYTES = 2500
#: Fraction of the available memory a run may plan to use.
USABLE_FRACTION = 0.9
#: Runs whose simulation took less than this (seconds) do not update the measured rate.
MIN_MEASURED_SECONDS = 1.0
#: Version of the measured rates' entries: those of another version are not used (before
#: version 2 a run that compiled the kernels recorded its compilation as simulation time).
RATES_VERSION = 2
#: Environment variable naming the folder of the measured rates.
CACHE_VARIABLE = "COMMSCHED_CACHE_DIR"


class ResourceError(ConfigError):
    """A run that cannot fit in this machine's memory (refused before it starts)."""


def format_bytes(count: float) -> str:
    """``1.3 GiB``-style size."""
    for unit, size in (("TiB", 1 << 40), ("GiB", 1 << 30), ("MiB", 1 << 20)):
        if count >= size:
            return f"{count / size:.3g} {unit}"
    return f"{count / 1024:.3g} KiB"


def format_seconds(seconds: float) -> str:
    """A duration in words (``"under 1 s"``, ``"40 s"``, ``"3 min"``, ...)."""
    if seconds < 1:
        return "under 1 s"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    if seconds < 2 * 86400:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.3g} days"


# -- the machine --------------------------------------------------------------------------

def _meminfo() -> dict[str, int]:
    out = {}
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            key, _, value = line.partition(":")
            parts = value.split()
            if parts and parts[0].isdigit():
                out[key] = int(parts[0]) * (1024 if parts[1:] == ["kB"] else 1)
    except OSError:
        pass
    return out


def _cgroup_room() -> int | None:
    """Memory left under this process's cgroup (v2) limit, if it has one."""
    try:
        for line in Path("/proc/self/cgroup").read_text().splitlines():
            if line.startswith("0::"):
                folder = Path("/sys/fs/cgroup") / line[3:].lstrip("/")
                limit = (folder / "memory.max").read_text().strip()
                if limit == "max":
                    return None
                used = int((folder / "memory.current").read_text().strip())
                return max(0, int(limit) - used)
    except (OSError, ValueError):
        pass
    return None


def available_memory() -> int | None:
    """Bytes this process can still allocate without swapping: ``MemAvailable`` of
    ``/proc/meminfo`` (else the free physical pages), and at most what a cgroup limit
    leaves; None when the system does not say."""
    info = _meminfo()
    room = info.get("MemAvailable")
    if room is None:
        try:
            room = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            room = None
    limit = _cgroup_room()
    if limit is not None:
        room = limit if room is None else min(room, limit)
    return room


def _resident() -> int:
    """This process's resident memory now (bytes)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        import resource  # POSIX only: loaded where /proc is missing
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


# -- measured rates -----------------------------------------------------------------------

def _rates_file() -> Path:
    folder = os.environ.get(CACHE_VARIABLE)
    if folder:
        return Path(folder) / "rates.json"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "commsched" / "rates.json"


def measured_rate(engine: str) -> tuple[float, str] | None:
    """``(system-steps per second, date)`` of the last run measured on this machine with
    ``engine`` (``"numba"``, ``"numpy"``, or a :func:`rate_key`), or None."""
    try:
        entry = json.loads(_rates_file().read_text())[engine]
        if entry.get("version") != RATES_VERSION:
            return None        # an older measurement could include the kernels' compilation
        return float(entry["rate"]), str(entry["measured"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def record_rate(engine: str, system_steps: int, seconds: float) -> None:
    """Remember the rate of a simulation for later estimates (runs shorter than
    ``MIN_MEASURED_SECONDS`` are ignored; a cache folder that cannot be written is too)."""
    if seconds < MIN_MEASURED_SECONDS or system_steps <= 0:
        return
    path = _rates_file()
    try:
        rates = json.loads(path.read_text())
        if not isinstance(rates, dict):
            rates = {}
    except (OSError, ValueError):
        rates = {}
    rates[engine] = {"rate": system_steps / seconds, "system_steps": int(system_steps),
                     "seconds": round(seconds, 3), "measured": time.strftime("%Y-%m-%d"),
                     "version": RATES_VERSION}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(f".{os.getpid()}.tmp")
        partial.write_text(json.dumps(rates, indent=1) + "\n")
        partial.replace(path)          # atomic: concurrent runs never see half a file
    except OSError:
        pass


# -- the estimate -------------------------------------------------------------------------

@dataclass(frozen=True)
class Estimate:
    """Memory and time of one run, before it starts.

    Attributes
    ----------
    parts : dict of str to int
        Peak bytes by what needs them (``interpreter``, ``plant``, ``simulation``,
        ``per-system statistics``, ``criterion``, ``files``); the peak is not their sum,
        see :attr:`memory`.
    memory : int
        Estimated peak of the process (bytes).
    system_steps : int
        Of the simulation and of the criterion's simulations.
    engine : str
        ``"numba"`` or ``"numpy"``.
    rate : float
        System-steps per second the time is estimated with.
    rate_measured : str or None
        Date of the measurement on this machine, None for the default rate.
    reduce : tuple of str
        What to reduce, largest contribution first (``scenario.systems = 1000000000``).
    plant_estimated : bool
        Whether the plant's own memory is included.
    criterion_steps : int
        The share of ``system_steps`` that the simulation criterion simulates.
    """

    parts: dict[str, int]
    memory: int
    system_steps: int
    engine: str
    rate: float
    rate_measured: str | None
    reduce: tuple[str, ...] = ()
    plant_estimated: bool = True
    criterion_steps: int = 0

    @property
    def seconds(self) -> float:
        """Estimated wall time of the simulations."""
        return self.system_steps / self.rate

    def describe(self) -> str:
        """One line: memory and time with where the rate comes from."""
        source = (f"measured here on {self.rate_measured}" if self.rate_measured
                  else "a cautious default until a run measures this machine")
        time_ = format_seconds(self.seconds)
        time_ = time_ if time_.startswith("under") else f"about {time_}"
        return (f"estimated peak memory {format_bytes(self.memory)}, time {time_} "
                f"({self.system_steps:.3g} system-steps at "
                f"{self.rate:.2g}/s with the {self.engine} engine, {source})")

    def details(self) -> list[str]:
        """The parts, one line each."""
        lines = [f"  {name}: {format_bytes(size)}" for name, size in self.parts.items()
                 if size > 0]
        if not self.plant_estimated:
            lines.append("  (the plant's own memory is not included)")
        return lines

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {"memory_bytes": self.memory, "parts": dict(self.parts),
                "system_steps": self.system_steps, "criterion_system_steps":
                self.criterion_steps, "seconds": self.seconds, "engine": self.engine,
                "rate": self.rate, "rate_measured": self.rate_measured}


def rate_key(scenario: Any, engine: str) -> str:
    """Under which name the rate of ``engine`` on the scenario's kind of plant is kept: the
    engine's name for linear fleets, ``"numpy:<dynamics kind>"`` for other plants (whose
    own simulation, e.g. MuJoCo physics, sets the pace).

    Parameters
    ----------
    scenario : Scenario
    engine : {"numba", "numpy"}
    """
    if _linear(scenario):
        return engine
    return f"{engine}:{scenario.dynamics['kind']}"


def _linear(scenario: Any) -> bool:
    """Whether the scenario's plant is a linear fleet (the built-in dynamics kinds)."""
    return isinstance(scenario.dynamics, (RandomUniformDynamics, MatricesDynamics))


def _engine(scenario: Any, traces: bool, policies: Any = (), system_steps: int | None = None
            ) -> str:
    """The engine a run of the scenario takes: numpy for traces, other plants, without
    numba, with ``COMMSCHED_BACKEND=numpy``, with a policy that reacts to
    re-identified models in Python between steps (:func:`~commsched.policies.base.
    reacts_in_python`: the compiled engine refuses those), and for a run
    of fewer than :data:`~commsched.pipeline.AUTO_COMPILED_MIN` ``system_steps``."""

    if traces or not _linear(scenario) or importlib.util.find_spec("numba") is None:
        return "numpy"
    if numpy_forced():
        return "numpy"
    if any(reacts_in_python(policy) for policy in policies):
        return "numpy"
    if system_steps is not None and not compiled_pays_off(system_steps):
        return "numpy"
    return "numba"


def _makeup(scenario: Any) -> list[dict[str, bool]]:
    """Per phase of a linear fleet: which parts of its model are per system, and which are
    new arrays in that phase (``new_A``, ``new_covariance``, ``new_mean``)."""
    dynamics, noise = scenario.dynamics, scenario.noise
    settings = scenario.scenario
    shared = (np.ndim(dynamics.A) == 2) if isinstance(dynamics, MatricesDynamics) \
        else bool(dynamics.shared)
    if isinstance(noise, GaussianNoise):
        given = noise.covariance if noise.covariance is not None else noise.variance
        dims = np.ndim(given) if given is not None else 0
        uniform = dims in (0, 2)
        isotropic = noise.covariance is None and dims <= 1
    else:
        disturbed = int(round(noise.fraction * settings.systems))
        uniform = disturbed in (0, settings.systems) or noise.ratio == 1.0
        isotropic = True
    mean = noise.mean
    phase = {"shared": shared, "uniform": uniform, "isotropic": isotropic,
             "uniform_mean": mean is None or np.ndim(mean) <= 1,
             "new_A": True, "new_covariance": True, "new_mean": True}
    phases = [dict(phase)]
    for step in scenario.change_steps:
        phase.update(new_A=False, new_covariance=False, new_mean=False)
        for change in (c for c in scenario.change if c.step == step):
            everyone = change.systems is None
            if change.A is not None:
                phase["new_A"] = True
                phase["shared"] = phase["shared"] and everyone and np.ndim(change.A) == 2
            for value, full in ((change.variance, False), (change.covariance, True)):
                if value is None:
                    continue
                phase["new_covariance"] = True
                if not everyone or np.ndim(value) not in (0, 2):
                    phase["uniform"] = False
                phase["isotropic"] = phase["isotropic"] and not full and np.ndim(value) <= 1
            if change.mean is not None:
                phase["new_mean"] = True
                if not everyone or np.ndim(change.mean) > 1:
                    phase["uniform_mean"] = False
        phases.append(dict(phase))
    return phases


def _engine_bytes(engine: str, policies: int, runs: int, systems: int, state_dim: int,
                  steps: int, phases: int, per_system: bool, traces: bool,
                  score_bytes: int) -> tuple[int, int]:
    """``(state, per-system statistics)`` bytes of one simulation."""
    P, R, N, n, T = policies, runs, systems, state_dim, steps
    cells = P * R * N
    per_system_bytes = 8 * P * T * N * (3 if per_system else 0)  # sums, their total, mean
    if engine == "numba":
        state = 8 * cells * (n + 1) + score_bytes * cells
        if N <= SMALL_FLEET:
            chunks = math.ceil(R / max(1, CHUNK_SYSTEMS // N))
            group = 8 * P * (4 * T + phases * N + (T * N if per_system else 0))
            groups = int(min(max(_GROUP_BYTES // group, 1), min(chunks, _MAX_GROUPS)))
            state += groups * 8 * P * (5 * T + phases * N)
            per_system_bytes = groups * 8 * P * T * N * (1 if per_system else 0) + \
                2 * 8 * P * T * N * (1 if per_system else 0)
        else:
            state += 8 * cells + 8 * P * phases * N      # selection candidates, phase sums
    else:
        # errors and their propagation (n each), squares, scratch, masks, per-system sums
        state = 8 * cells * (2 * n + 3) + 4 * cells + 16 * P * phases * N + (64 << 20)
        if traces:
            state += 10 * P * R * T * N
    return int(state), int(per_system_bytes)


def _detection_bytes(scenario: Any, engine: str, policies: int, runs: int, systems: int,
                     state_dim: int) -> int:
    """The arrays of a simulation's change detection (:class:`commsched.detection.
    DetectionRun`): per sensor its state and CUSUM sums, model, window slot and flags; per
    policy and sensor the estimator's model and announcement; the windows' sums (the
    expected share of sensors collecting one, at least a chunk of slots per region of
    sensors, arrays that double as they grow); and the numpy engine's temporaries of the
    detectors' step."""
    settings = (scenario.detection.build() if scenario.detection is not None
                else DetectionSettings())
    P, R, N, n = policies, runs, systems, state_dim
    sensors = R * N * (8 * (n + 2) + 2 * 8 + 3)
    estimators = P * R * N * (5 * 8 + 1)
    length = max(settings.window, settings.refine_window)
    collecting = min(1.0, settings.false_alarm_rate * length) * R * N
    slots = max(collecting, CHUNK_SLOTS * R * math.ceil(N / REGION_SYSTEMS))
    windows = 2 * slots * 8 * (3 * n * n + 2 * n + 8)
    scratch = R * N * 8 * (4 * n + 6) if engine == "numpy" else R * N * 10
    return int(sensors + estimators + windows + scratch)


def estimate(scenario: Any, *, runs: int | None = None, per_system: bool | None = None,
             traces: bool = False, files: bool = True, simulation: bool = True,
             criterion: bool | None = None, report: bool = False) -> Estimate:
    """Estimate the peak memory and the time of running ``scenario``.

    Parameters
    ----------
    scenario : Scenario
        A validated scenario.
    runs : int, optional
        Override ``scenario.runs`` (a sweep's chunk of runs).
    per_system : bool, optional
        Override ``scenario.per_system``.
    traces : bool
        Full traces are kept (numpy engine, ``(P, R, T, N)`` arrays).
    files : bool
        Count what saving the result needs.
    simulation : bool
        Count the Monte-Carlo simulation of the scenario's policies (False: the model, the
        bounds and the criterion only, as ``commsched advise`` and a sweep's criteria task).
    criterion : bool, optional
        Count the simulation criterion, once per phase: by default each adaptive policy's
        own (with ``simulation``) or the default one (without, as ``advise`` and a sweep's
        criteria task run it); True: the policies' own or else the default one; False:
        none (a sweep's chunk of runs follows decisions already taken).
    report : bool
        Count a per-system report (``advise``: one record per system and phase).
    """

    settings = scenario.scenario
    N, n, T = settings.systems, settings.state_dim, settings.steps
    R = settings.runs if runs is None else runs
    per_system = settings.per_system if per_system is None else per_system
    policies = build_policies(scenario)
    P = len(policies)
    engine = _engine(scenario, traces, policies, P * R * N * T)
    linear = _linear(scenario)
    phases = 1 + len(scenario.change_steps)
    # What the policies' scores keep per run and system (Policy.memory): the compiled engine
    # holds one array for all policies when any of them needs it.
    score_bytes = max((policy.memory for policy in policies), default=0)

    # The plant's model: per phase, the per-system parts (a shared part is one copy).
    plant = 0
    makeup = _makeup(scenario) if linear else []
    matrix, vector = 8 * N * n * n, 8 * N * n
    for phase in makeup:
        if not phase["shared"] and phase["new_A"]:
            plant += matrix
        if not phase["uniform"]:
            plant += matrix + 8 * N              # each phase's noise factors
            if phase["new_covariance"]:
                plant += matrix
        if not phase["uniform_mean"] and phase["new_mean"]:
            plant += vector
    if engine == "numba" and any(not p["isotropic"] for p in makeup):
        plant += matrix                          # the kernels' contiguous copy of factors

    # The simulation criterion: its own fleet of 2 policies (reduced when alike).
    criterion_peak, criterion_steps = 0, 0
    network = scenario.network
    decisions = phases
    own = [(p.horizon, p.criterion_runs) for p in policies
           if isinstance(p, Adaptive) and p.criterion == "simulation" and p.decisions is None]
    if criterion is None:
        criteria = own if simulation else [(200, None)]
    else:
        criteria = (own or [(200, None)]) if criterion else []
    for horizon, given_runs in criteria:
        alike = linear and all(p["shared"] and p["uniform"] and p["uniform_mean"]
                               for p in makeup)
        systems, _, _ = (reduced_fleet(N, network.slots_periodic, network.slots_predictive)
                         if alike else (N, 0, 0))
        criterion_r = criterion_runs(systems, given_runs)
        state, _ = _engine_bytes(engine, 2, criterion_r, systems, n, horizon, 2,
                                 False, False, 0)
        own_plant = 0 if alike else 3 * matrix + vector
        criterion_peak = max(criterion_peak, state + own_plant)
        criterion_steps += decisions * 2 * criterion_r * systems * horizon

    main_state, per_system_bytes = (_engine_bytes(engine, P, R, N, n, T, phases, per_system,
                                                  traces, score_bytes)
                                    if simulation else (0, 0))
    detecting = any(detects_changes(p) for p in policies)
    detection_bytes = (_detection_bytes(scenario, engine, P, R, N, n)
                       if simulation and detecting else 0)
    main_state += detection_bytes
    # With gusts, both engines keep each run's mean at every step and the ages.
    gusts = len(getattr(scenario, "gust", ()) or ()) if simulation else 0
    gust_bytes = 8 * P * R * (T + N) if gusts else 0
    main_state += gust_bytes
    saved = 0
    if files and simulation:
        saved = 8 * P * phases * N * 2           # the result's per-system phase means
        if per_system:
            saved += PER_SYSTEM_ROW_BYTES * P * T * N
    # The bounds: a few per-system vectors, and powers of per-system matrices.
    bounds_bytes = 5 * 8 * N + (3 * matrix if makeup and not makeup[0]["shared"] else 0)
    report_bytes = REPORT_ROW_BYTES * N * phases if report else 0
    base = max(BASE_BYTES, _resident())
    parts = {"interpreter": base, "plant": plant, "simulation": main_state,
             **({"of which detection": detection_bytes} if detection_bytes else {}),
             **({"of which gusts": gust_bytes} if gust_bytes else {}),
             "per-system statistics": per_system_bytes, "criterion": criterion_peak,
             "bounds": bounds_bytes, "files": saved, "report": report_bytes}
    memory = base + plant + max(criterion_peak, main_state + per_system_bytes + saved,
                                bounds_bytes + report_bytes)
    steps = (P * R * N * T if simulation else 0) + criterion_steps
    measured = measured_rate(rate_key(scenario, engine))
    rate, when = measured if measured is not None else (DEFAULT_RATES[engine], None)
    if measured is None and not linear:
        rate = DEFAULT_RATES["numpy"] / 20      # physics simulated step by step

    # What to reduce: the factors of the largest part, the largest factor first.
    reduce: list[str] = []
    engine_part = main_state + saved
    if per_system and per_system_bytes + saved >= engine_part - saved:
        reduce += ["per-system statistics (--per-system, scenario.per_system)",
                   f"scenario.steps ({T})"]
    if simulation and engine_part >= plant + bounds_bytes + report_bytes and R > N:
        reduce.append(f"scenario.runs ({R})")
    reduce.append(f"scenario.systems ({N})")
    if simulation and R > 1 and f"scenario.runs ({R})" not in reduce:
        reduce.append(f"scenario.runs ({R})")
    if simulation and P > 1:
        reduce.append(f"the number of policies ({P})")
    return Estimate(parts=parts, memory=int(memory), system_steps=int(steps), engine=engine,
                    rate=rate, rate_measured=when, reduce=tuple(reduce),
                    plant_estimated=linear, criterion_steps=int(criterion_steps))


def check(estimate: Estimate, *, available: int | None = None, what: str = "the run") -> None:
    """Refuse ``estimate`` if it cannot fit in the memory available.

    Parameters
    ----------
    estimate : Estimate
    available : int, optional
        Bytes available (default: :func:`available_memory` plus this process's resident
        memory, which the estimate counts).
    what : str
        What is refused, for the message.

    Raises
    ------
    ResourceError
        With the estimate and what to reduce.
    """
    if available is None:
        room = available_memory()
        if room is None:
            return
        available = room + _resident()
    if estimate.memory <= USABLE_FRACTION * available:
        return
    listed = (", ".join(estimate.reduce[:-1]) + " or " + estimate.reduce[-1]
              if len(estimate.reduce) > 1 else estimate.reduce[0])
    raise ResourceError(
        f"{what} needs about {format_bytes(estimate.memory)} of memory, but "
        f"{format_bytes(available)} are available (estimated before allocating anything; "
        f"time {format_seconds(estimate.seconds)} at {estimate.rate:.2g} system-steps/s); "
        f"reduce {listed}")
