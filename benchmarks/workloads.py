"""The fixed workloads of the benchmark suite.

(a) the paper's synthetic experiment, exactly as ``commsched run paper-synthetic`` builds
    it (N = 20, n = 4, T = 300, all its policies together), with R = 1000 replicates;
(b) N = 1e5, R = 1, T = 300, with one shared A and with one A per system;
(c) N = 1e6, R = 1, T = 100, shared A.

(b) and (c) scale the paper's network: ``K_per = N / 4`` and ``K_pred = N / 10`` slots,
``delta = 0.1``, noise variance 0.01, stable 4 x 4 matrices with U[-1, 1] entries.
(b) also runs with a lossy channel (Bernoulli loss 0.1, and bursty Gilbert-Elliott loss):
the channel stage's cost against the same workload without it; with shared A, under
the schedulers beyond the paper (optimised-periodic, max-age, whittle and aloha with
``K_per``, random-priority with ``K_pred``); and with change detection (the same policy with
``changes = "detected"``, default ``[detection]`` settings, and once at a false-alarm rate
of 1e-5, where windows are rare): the detectors' cost against the same workload without
them, and how much of it the false alarms' re-identification windows make; and with
measuring sensors (:data:`MEASURED_C`, :data:`MEASURED_R`, a steady-state Kalman filter at
each sensor): their cost against the same fleet with sensors that see the state.

A workload may name a *twin*, timed in alternation with it so that the machine's drift
cancels in their ratio: a lossy row's twin is the same workload without the channel, a
detecting row's the same workload without the detectors, and every other large-fleet row's
twin is round-robin on the same fleet (a measuring row's: the same policy with full-state
sensors).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import commsched
from commsched import Channel, LinearFleet, Policy, Predictive, RoundRobin
from commsched.channels import Bernoulli, GilbertElliott
from commsched.detection import DetectionSettings, detected
from commsched.policies import Aloha, MaxAge, OptimisedPeriodic, RandomPriority, Whittle

STATE_DIM = 4
DELTA = 0.1
VARIANCE = 0.01


@dataclass
class Workload:
    """One row of the table: a plant, policies and a size."""

    label: str
    plant: LinearFleet
    policies: list[Policy]
    runs: int
    steps: int
    seed: int = 1
    notes: dict = field(default_factory=dict)
    channel: Channel | None = None
    #: The same workload without what this row measures the cost of (its channel, its
    #: detectors), timed in alternation with it; None: no such twin.
    twin: Workload | None = None
    #: The ``[detection]`` settings of a detecting row (None: the defaults).
    detection: DetectionSettings | None = None

    @property
    def system_steps(self) -> int:
        """System-steps of one simulation: one system advanced one step under one policy."""
        return len(self.policies) * self.runs * self.plant.systems * self.steps

    def simulate(self, backend: str = "auto") -> commsched.SimulationResult:
        """Run the workload once."""
        return commsched.simulate(self.plant, self.policies, runs=self.runs,
                                  steps=self.steps, seed=self.seed, backend=backend,
                                  channel=self.channel, detection=self.detection)


def stable_matrix(rng: np.random.Generator, n: int = STATE_DIM) -> np.ndarray:
    """U[-1, 1] entries, redrawn until the spectral radius is below 1 (as paper-synthetic)."""
    while True:
        A = rng.uniform(-1.0, 1.0, (n, n))
        if np.abs(np.linalg.eigvals(A)).max() < 1.0:
            return A


def stable_matrices(rng: np.random.Generator, count: int, n: int = STATE_DIM) -> np.ndarray:
    """``count`` U[-1, 1] matrices, each scaled to spectral radius at most 0.95."""
    A = rng.uniform(-1.0, 1.0, (count, n, n))
    radius = np.abs(np.linalg.eigvals(A)).max(axis=-1)
    return A * np.minimum(1.0, 0.95 / radius)[:, None, None]


def paper_synthetic(runs: int = 1000) -> Workload:
    """Workload (a): the registered ``paper-synthetic`` experiment with ``runs`` replicates."""
    from commsched.experiments.registry import get_experiment
    from commsched.experiments.scenario import build_plant, build_policies, scenario_seed

    scenario = get_experiment("paper-synthetic").replace({"scenario.runs": runs})
    plant = build_plant(scenario)
    # The policies that know the changes (the one that detects them runs on the numpy
    # engine: its criterion decides per run between steps).
    policies = [p for p in build_policies(scenario) if p.changes == "known"]
    seed = scenario_seed(scenario, 1)
    s = scenario["scenario"]
    return Workload(f"(a) paper-synthetic, N={plant.systems}, {len(policies)} policies",
                    plant, policies, runs=s["runs"], steps=s["steps"], seed=seed,
                    notes={"policies": [p.name for p in policies]})


#: The schedulers of the large-fleet rows, by kind, from ``N``: ``K_per = N / 4`` slots,
#: ``K_pred = N / 10`` for the kinds that pay for a priority exchange.
SCHEDULERS = {
    "round-robin": lambda N: RoundRobin(max(1, N // 4), DELTA),
    "predictive": lambda N: Predictive(max(1, N // 10), DELTA),
    "optimised-periodic": lambda N: OptimisedPeriodic(max(1, N // 4), DELTA),
    "max-age": lambda N: MaxAge(max(1, N // 4), DELTA),
    "whittle": lambda N: Whittle(max(1, N // 4), DELTA),
    "aloha": lambda N: Aloha(max(1, N // 4), DELTA),
    "random-priority": lambda N: RandomPriority(max(1, N // 10), DELTA),
}


#: What the sensors of the measuring rows see: the first two of the four states, each with
#: noise variance :data:`MEASURED_R` (the noise's own variance).
MEASURED_C = np.eye(STATE_DIM)[:2]
MEASURED_R = VARIANCE


def fleet(systems: int, *, shared: bool, measuring: bool = False) -> LinearFleet:
    """The fleet of workloads (b) and (c); ``measuring``: its sensors measure
    :data:`MEASURED_C` with noise :data:`MEASURED_R`."""
    rng = np.random.default_rng(2023)
    A = stable_matrix(rng) if shared else stable_matrices(rng, systems)
    if measuring:
        return LinearFleet(A, covariance=VARIANCE, systems=systems, C=MEASURED_C,
                           R=MEASURED_R)
    return LinearFleet(A, covariance=VARIANCE, systems=systems)


def large_fleet(systems: int, steps: int, policy: str, *, shared: bool,
                label: str, channel: Channel | None = None,
                plant: LinearFleet | None = None,
                twin: Workload | None = None, detect: bool = False,
                false_alarm_rate: float | None = None) -> Workload:
    """Workloads (b) and (c): one policy (a kind of :data:`SCHEDULERS`) on a large fleet,
    one replicate; ``plant`` reuses a fleet built by :func:`fleet` (with ``detect``, the
    same policy with detected changes, default detection settings or the given
    ``false_alarm_rate``, its twin the same workload without the detectors)."""
    plant = fleet(systems, shared=shared) if plant is None else plant
    lossy = "" if channel is None else f", {channel!r}"
    label = f"{label} N={systems:.0e}, {'shared' if shared else 'per-system'} A, " \
            f"{policy}{lossy}"
    scheme = SCHEDULERS[policy](systems)
    if detect:
        plain = Workload(label, plant, [scheme], runs=1, steps=steps)
        settings, rate = None, ""
        if false_alarm_rate is not None:
            settings = DetectionSettings(false_alarm_rate=false_alarm_rate)
            rate = f", false_alarm_rate {false_alarm_rate:g}"
        return Workload(f"{label}, detecting{rate}", plant, [detected(scheme)], runs=1,
                        steps=steps, twin=plain, notes={"twin": "detection"},
                        detection=settings)
    return Workload(label, plant, [scheme], runs=1, steps=steps, channel=channel, twin=twin)


def suite(quick: bool = False) -> list[Workload]:
    """The workloads of the table, full size or (``quick``) small enough for CI."""
    from dataclasses import replace
    runs_a = 20 if quick else 1000
    size_b, steps_b = (10_000, 30) if quick else (100_000, 300)
    size_c, steps_c = (50_000, 10) if quick else (1_000_000, 100)
    rows = [paper_synthetic(runs_a)]
    for shared in (True, False):
        plant = fleet(size_b, shared=shared)
        rr = large_fleet(size_b, steps_b, "round-robin", shared=shared, label="(b)",
                         plant=plant)
        rows += [rr, large_fleet(size_b, steps_b, "predictive", shared=shared, label="(b)",
                                 plant=plant, twin=rr)]
    plant = rows[1].plant
    for channel in (Bernoulli(0.1), GilbertElliott(0.05, 0.3)):
        for policy in ("round-robin", "predictive"):
            lossy = large_fleet(size_b, steps_b, policy, shared=True, label="(b)",
                                channel=channel, plant=plant)
            rows.append(replace(lossy, twin=replace(lossy, channel=None),
                                notes={"twin": "channel"}))
    for policy in ("optimised-periodic", "max-age", "whittle", "aloha", "random-priority"):
        rows.append(large_fleet(size_b, steps_b, policy, shared=True, label="(b)",
                                plant=plant, twin=rows[1]))
    for shared in (True, False):
        plant = rows[1].plant if shared else rows[3].plant
        for policy in ("round-robin", "predictive"):
            rows.append(large_fleet(size_b, steps_b, policy, shared=shared, label="(b)",
                                    plant=plant, detect=True))
    rows.append(large_fleet(size_b, steps_b, "round-robin", shared=True, label="(b)",
                            plant=rows[1].plant, detect=True, false_alarm_rate=1e-5))
    measured = fleet(size_b, shared=True, measuring=True)
    for index, policy in ((1, "round-robin"), (2, "predictive")):
        row = large_fleet(size_b, steps_b, policy, shared=True, label="(b)", plant=measured)
        rows.append(replace(row, label=f"{row.label}, measuring sensors", twin=rows[index],
                            notes={"twin": "sensing"}))
    plant = fleet(size_c, shared=True)
    rr = large_fleet(size_c, steps_c, "round-robin", shared=True, label="(c)", plant=plant)
    rows += [rr, large_fleet(size_c, steps_c, "predictive", shared=True, label="(c)",
                             plant=plant, twin=rr)]
    return rows
