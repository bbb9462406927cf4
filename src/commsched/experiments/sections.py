"""The records of the scenario's sections that describe the plant, the horizon and the
network: ``[scenario]``, ``[dynamics]``, ``[noise]``, ``[[change]]``, ``[network]`` and
``[expect]``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..channels import channel_kinds, channel_options
from ..errors import (
    ConfigError,
    as_matrix_stack,
    check_choice,
    check_covariance,
    check_mean,
)
from ..pipeline import RESETS
from ..systems.gusts import Gust, check_gusts
from ..systems.sensing import check_measurement, check_measurement_noise
from .records import (
    Boolean,
    Choice,
    Fraction,
    Frozen,
    Indices,
    Integer,
    ListOf,
    Numbers,
    Real,
    Record,
    Table,
    Text,
    as_table,
    entry,
    freeze,
)

__all__ = ["EXPECT_WINNERS", "ChangeSection", "ExpectSection", "GaussianNoise", "GustSection",
           "MatricesDynamics", "RandomUniformDynamics", "ScenarioSection", "SensingSection",
           "TwoLevelNoise", "parse_noise"]

#: ``expect.winners`` entries.
EXPECT_WINNERS = ("tie", "round-robin", "predictive")


@dataclass(frozen=True, kw_only=True, eq=False)
class ScenarioSection(Record):
    """``[scenario]``: the fleet's size, the horizon, the Monte-Carlo settings, the threshold.

    Attributes
    ----------
    name, description : str
    systems : int
        ``N`` (at least 2).
    state_dim : int
        ``n``.
    steps, runs, seed : int
        Horizon ``T``, Monte-Carlo replicates ``R``, seed of everything random.
    delta : float
        Trigger threshold (paper eq. 4) of every policy without its own ``delta``.
    per_system : bool
        Keep per-system statistics.
    reset : {"noise", "zero"}
        What a delivered message resets the error to: the noise ``v(k)`` (the paper) or zero
        (the message carries the state at reception); see docs/semantics.md.
    """

    name: str | None = entry(Text(), None, doc="name of the scenario (output folder, titles)")
    description: str = entry(Text(), "", doc="free text, copied into summary.json")
    systems: int = entry(Integer(minimum=2), doc="number of systems N")
    state_dim: int = entry(Integer(minimum=1), doc="state dimension n")
    steps: int = entry(Integer(minimum=1), 300, doc="horizon T (steps per run)")
    runs: int = entry(Integer(minimum=1), 200, doc="Monte-Carlo runs")
    seed: int = entry(Integer(minimum=0), 1, doc="seed of everything random")
    delta: float = entry(Real(minimum=0.0), doc="trigger threshold on the squared error")
    per_system: bool = entry(Boolean(), False, doc="keep per-system statistics")
    reset: str = entry(Choice(RESETS), "noise",
                       doc="a delivered message resets the error to the noise v(k) (paper) "
                           "or to zero")


# -- dynamics --------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True, eq=False)
class RandomUniformDynamics(Record):
    """``[dynamics] kind = "random-uniform"``: entries of A drawn i.i.d. from U[low, high].

    Attributes
    ----------
    kind : str
    low, high : float
        Range of the entries.
    shared : bool
        One matrix for all systems, or one per system.
    stable : bool
        Redraw until the spectral radius is below 1.
    spectral_radius : float, optional
        Rescale each drawn matrix to this spectral radius.
    """

    kind: str = entry(Choice(("random-uniform",)), "random-uniform", doc="plant kind")
    low: float = entry(Real(), -1.0, doc="lower end of the entries' range")
    high: float = entry(Real(), 1.0, doc="upper end of the entries' range (> low)")
    shared: bool = entry(Boolean(), True, doc="one matrix shared by all systems")
    stable: bool = entry(Boolean(), False,
                         doc="redraw until the spectral radius is below 1")
    spectral_radius: float | None = entry(Real(minimum=0.0, strict=True), None,
                                          doc="rescale A to exactly this spectral radius")

    def checked(self, field: str, **fleet: Any) -> RandomUniformDynamics:
        """The range is not empty (the draw has the fleet's shape by construction)."""
        if not self.high > self.low:
            raise ConfigError(f"{field}.high: expected a number > {field}.low = {self.low}, "
                              f"got {self.high}")
        return self


@dataclass(frozen=True, kw_only=True, eq=False)
class MatricesDynamics(Record):
    """``[dynamics] kind = "matrices"``: A given, one matrix (shared) or one per system.

    Attributes
    ----------
    kind : str
    A : ndarray, shape (n, n) or (N, n, n)
    """

    kind: str = entry(Choice(("matrices",)), doc="plant kind")
    A: np.ndarray = entry(Numbers(), doc="one n x n matrix (shared) or a list of N matrices",
                          missing="dynamics.A: expected a matrix or a list of N matrices, "
                                  "got nothing")

    def checked(self, field: str, *, systems: int, state_dim: int, **fleet: Any
                ) -> MatricesDynamics:
        """Square matrices of size ``n``, ``N`` of them if a list; frozen."""
        A = as_matrix_stack(f"{field}.A", self.A, systems=systems, state_dim=state_dim)
        return MatricesDynamics(kind="matrices", A=freeze(A))


# -- noise -----------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True, eq=False)
class GaussianNoise(Record):
    """``[noise] kind = "gaussian"``: v_i(k) ~ N(mean_i, Sigma_i).

    Attributes
    ----------
    kind : str
    variance : float or ndarray, optional
        ``Sigma = variance I``: one variance, a list of ``N``, an (n, n) matrix or ``N`` of
        them (as given; 1.0 when neither this nor ``covariance`` is given).
    covariance : ndarray, shape (n, n) or (N, n, n), optional
        One covariance shared by all systems or ``N`` of them, as given (exclusive with
        ``variance``).
    mean : float or ndarray, optional
        A scalar, an ``n``-vector or an (N, n) array (as given).
    """

    kind: str = entry(Choice(("gaussian",)), "gaussian", doc="noise kind")
    variance: float | np.ndarray | None = entry(
        Numbers(), None, doc="variance (Sigma = variance I): a number, a list of N, an n x n "
                             "matrix or N of them (default 1)")
    covariance: np.ndarray | None = entry(
        Numbers(), None, doc="covariance: an n x n matrix or N of them (instead of variance)")
    mean: float | np.ndarray | None = entry(
        Numbers(), None, doc="noise mean: a number, a vector of n or an N x n array")

    def checked(self, field: str, *, systems: int, state_dim: int, **fleet: Any
                ) -> GaussianNoise:
        """One of variance and covariance (variance 1 when neither), each and the mean of
        the fleet's shape."""
        if self.variance is not None and self.covariance is not None:
            raise ConfigError(f"{field}: expected one of {field}.variance or "
                              f"{field}.covariance, got both")
        record = self
        if self.covariance is not None:
            check_covariance(f"{field}.covariance", self.covariance, systems=systems,
                             state_dim=state_dim)
            # Kept as given (one shared matrix stays one): the fleet resolves it.
            record = dataclasses.replace(
                self, covariance=freeze(np.asarray(self.covariance, dtype=float)))
        else:
            record = dataclasses.replace(self, variance=1.0 if self.variance is None
                                         else self.variance)
            check_covariance(f"{field}.variance", record.variance, systems=systems,
                             state_dim=state_dim)
        _check_noise_mean(field, self.mean, systems=systems, state_dim=state_dim)
        return record

    def covariance_argument(self, systems: int) -> float | np.ndarray:
        """What :class:`~commsched.LinearFleet` takes as ``covariance``.

        Parameters
        ----------
        systems : int
            ``N`` (unused; the same signature as :meth:`TwoLevelNoise.covariance_argument`).
        """
        return np.array(self.covariance) if self.covariance is not None else \
            np.asarray(self.variance, dtype=float)


@dataclass(frozen=True, kw_only=True, eq=False)
class TwoLevelNoise(Record):
    """``[noise] kind = "two-level"``: the last ``round(fraction N)`` systems have their
    variance multiplied by ``ratio``.

    Attributes
    ----------
    kind : str
    variance : float
        Variance of the nominal systems.
    ratio : float
        Factor of the disturbed systems' variance.
    fraction : float
        Fraction of disturbed systems, in [0, 1].
    mean : float or ndarray, optional
    """

    kind: str = entry(Choice(("two-level",)), doc="noise kind")
    variance: float = entry(Real(minimum=0.0), 0.01, doc="variance of the nominal systems")
    ratio: float = entry(Real(minimum=0.0), 10.0,
                         doc="factor on the variance of the disturbed systems")
    fraction: float = entry(Fraction(), 0.1,
                            doc="fraction of disturbed systems (the last round(fraction N))")
    mean: float | np.ndarray | None = entry(
        Numbers(), None, doc="noise mean: a number, a vector of n or an N x n array")

    def checked(self, field: str, *, systems: int, state_dim: int, **fleet: Any
                ) -> TwoLevelNoise:
        """The mean of the fleet's shape."""
        _check_noise_mean(field, self.mean, systems=systems, state_dim=state_dim)
        return self

    def covariance_argument(self, systems: int) -> np.ndarray:
        """The ``N`` variances, for :class:`~commsched.LinearFleet`'s ``covariance``.

        Parameters
        ----------
        systems : int
            ``N``.
        """
        variances = np.full(systems, self.variance)
        disturbed = int(round(self.fraction * systems))
        variances[systems - disturbed:] *= self.ratio
        return variances


def _check_noise_mean(field: str, mean: Any, *, systems: int, state_dim: int) -> None:
    if mean is not None:
        check_mean(f"{field}.mean", mean, systems=systems, state_dim=state_dim)


NOISE_KINDS: dict[str, type[GaussianNoise] | type[TwoLevelNoise]] = {
    "gaussian": GaussianNoise, "two-level": TwoLevelNoise}


def parse_noise(field: str, table: Any, *, systems: int, state_dim: int
                ) -> GaussianNoise | TwoLevelNoise:
    """The ``[noise]`` record of a linear fleet, by its ``kind`` (default ``"gaussian"``).

    Parameters
    ----------
    field : str
        ``"noise"``.
    table : any
    systems, state_dim : int
        ``N`` and ``n``.
    """
    table = as_table(field, table)
    kind = check_choice(f"{field}.kind", table.get("kind", "gaussian"), tuple(NOISE_KINDS))
    return NOISE_KINDS[kind].parse(field, {**table, "kind": kind}, systems=systems,
                                   state_dim=state_dim)


# -- changes ---------------------------------------------------------------------------------

def _channel_update_schema() -> dict[str, Any]:
    options: list[str] = []
    for kind in channel_kinds():
        options += [o for o in channel_options(kind) if o not in options]
    properties: dict[str, Any] = {"kind": {"enum": list(channel_kinds()),
                                           "description": "channel kind from this step on"}}
    properties.update({o: {"$ref": "#/definitions/probabilities"} for o in options})
    return {"type": "object", "properties": properties, "additionalProperties": False,
            "description": "fields of [channel] that change (a new kind starts afresh)"}


@dataclass(frozen=True, kw_only=True, eq=False)
class ChangeSection(Record):
    """``[[change]]`` of a linear fleet: new values from ``step`` on, for some or all systems.

    Attributes
    ----------
    step : int
        In ``1 .. steps - 1``.
    systems : tuple of int, optional
        The systems that change (all when omitted).
    variance, covariance, mean, A : float or ndarray, optional
        New values, as for :class:`~commsched.Change`.
    channel : Frozen, optional
        Fields of ``[channel]`` that change from ``step`` on (for every system).
    """

    step: int = entry(Integer(), doc="first step with the new values, in 1..steps-1")
    systems: tuple[int, ...] | None = entry(Indices(), None,
                                            doc="0-based indices of the changing systems "
                                                "(default: all)")
    variance: float | np.ndarray | None = entry(Numbers(), None,
                                                doc="new variance (one, or one per changing "
                                                    "system)")
    covariance: np.ndarray | None = entry(Numbers(), None, doc="new covariance")
    mean: float | np.ndarray | None = entry(Numbers(), None, doc="new noise mean")
    A: np.ndarray | None = entry(Numbers(), None,
                                 doc="new A: one matrix or one per changing system")
    channel: Frozen | None = entry(Table(_channel_update_schema), None,
                                   doc="channel fields that change from this step on")

    def checked(self, field: str, *, systems: int, state_dim: int, steps: int,
                **fleet: Any) -> ChangeSection:
        """The step inside the horizon, the systems among the fleet's, the new values of
        their shape (one or one per changing system)."""
        values = {key: getattr(self, key) for key in ("variance", "covariance", "mean", "A")
                  if getattr(self, key) is not None}
        step = self.step
        if not 0 < step < steps:
            raise ConfigError(f"{field}.step: expected a step in 1..{steps - 1} (inside the "
                              f"horizon scenario.steps = {steps}), got {step}")
        indices = self.systems
        if indices is not None:
            bad = [i for i in indices if not 0 <= i < systems]
            if bad:
                raise ConfigError(f"{field}.systems: expected indices in 0..{systems - 1}, "
                                  f"got {bad[0]}")
        count = systems if indices is None else len(indices)
        if "variance" in values and "covariance" in values:
            raise ConfigError(f"{field}: expected one of variance or covariance, got both")
        for key in ("variance", "covariance"):
            if key in values:
                check_covariance(f"{field}.{key}", values[key], systems=count,
                                 state_dim=state_dim)
        if "mean" in values:
            check_mean(f"{field}.mean", values["mean"], systems=count, state_dim=state_dim)
        if "A" in values:
            A = as_matrix_stack(f"{field}.A", values["A"], state_dim=state_dim)
            if A.ndim == 3 and A.shape[0] != count:
                raise ConfigError(f"{field}.A: expected {count} matrices, one per changed "
                                  f"system, got {A.shape[0]}")
        return self


# -- gusts ----------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True, eq=False)
class GustSection(Record):
    """``[[gust]]``: a transient disturbance of some systems (:class:`~commsched.systems.
    gusts.Gust`): from ``step``, for ``duration`` steps, their noise covariance times
    ``scale`` and ``mean`` added; ``count`` systems drawn per run (the same for every
    policy) or a fixed ``systems`` list.

    Attributes
    ----------
    step, duration : int
    scale : float
    count : int, optional
    systems : tuple of int, optional
    mean : float or ndarray, optional
    """

    step: int = entry(Integer(minimum=0), doc="first disturbed step, in 0..steps-1")
    duration: int = entry(Integer(minimum=1), doc="number of disturbed steps")
    scale: float = entry(Real(minimum=0.0), 1.0,
                         doc="factor on the noise covariance of the hit systems")
    count: int | None = entry(Integer(minimum=1), None,
                              doc="number of hit systems, drawn per run (the same for every "
                                  "policy); exclusive with systems")
    systems: tuple[int, ...] | None = entry(Indices(), None,
                                            doc="0-based indices of the hit systems (the "
                                                "same in every run); exclusive with count")
    mean: float | np.ndarray | None = entry(Numbers(), None,
                                            doc="force added to the residual of each hit "
                                                "system: a number or a vector of n")

    def checked(self, field: str, *, systems: int, state_dim: int, steps: int,
                **fleet: Any) -> GustSection:
        """The gust fits the fleet and the horizon (the order of several:
        :func:`check_gusts`)."""
        self.build(field, systems=systems, state_dim=state_dim, steps=steps)
        return self

    def build(self, field: str = "gust[0]", *, systems: int, state_dim: int,
              steps: int) -> Gust:
        """The :class:`~commsched.systems.gusts.Gust`, checked against the fleet.

        Parameters
        ----------
        field : str
            The table's dotted path, for messages.
        systems, state_dim, steps : int
        """
        gust = Gust(step=self.step, duration=self.duration, scale=self.scale,
                    count=self.count, systems=self.systems, mean=self.mean)
        name, _, index = field.rpartition("[")
        return check_gusts([gust], systems=systems, state_dim=state_dim, steps=steps,
                           field=name or field, first=int(index.rstrip("]") or 0))[0]


# -- expectations ----------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True, eq=False)
class ExpectSection(Record):
    """``[expect]``: the paper's claim about the scenario, checked after a run.

    Attributes
    ----------
    winners : tuple of str
        Per phase ``"tie"``, ``"round-robin"`` or ``"predictive"``.
    tie_tolerance : float
        Relative difference below which the schemes count as close.
    claim : str
        The claim in words.
    """

    winners: tuple[str, ...] = entry(ListOf(Choice(EXPECT_WINNERS)),
                                     doc="expected winner per phase")
    tie_tolerance: float = entry(Real(minimum=0.0), 0.1,
                                 doc="relative difference below which the schemes tie")
    claim: str = entry(Text(), "", doc="the claim in words")

    def checked(self, field: str, *, phases: int, **fleet: Any) -> ExpectSection:
        """One winner per phase of the scenario."""
        if len(self.winners) != phases:
            raise ConfigError(f"{field}.winners: expected a list of {phases} entries (one per "
                              f"phase), got {list(self.winners)!r}")
        return self


# -- sensing ---------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True, eq=False)
class SensingSection(Record):
    """``[sensing]``: sensors that measure ``y_i = C_i x_i + r_i``, ``r_i ~ N(0, R_i)``, and
    run the steady-state Kalman filter of their system (:mod:`commsched.systems.sensing`).

    Attributes
    ----------
    C : ndarray, shape (p, n) or (N, p, n), optional
        The measurement matrix, one shared or one per system (as given; the identity when
        omitted).
    R : float or ndarray
        The measurement noise covariance: a variance, a list of ``N``, a (p, p) matrix or
        ``N`` of them (as given).
    filtering : str
        Where the Kalman filter runs: ``"sensor"`` (it sends its estimate) or
        ``"estimator"`` (the sensor sends raw measurements; numpy engine).
    """

    C: np.ndarray | None = entry(
        Numbers(), None, doc="measurement matrix: p x n (p outputs), or a list of N of them "
                             "(default: the identity, every state measured)")
    R: float | np.ndarray = entry(
        Numbers(), doc="measurement noise covariance: a variance, a list of N variances, a "
                       "p x p matrix or a list of N of them",
        missing="sensing.R: expected the measurement noise covariance (a variance, a list of "
                "N, a p x p matrix or N of them), got nothing")
    filtering: str = entry(Choice(("sensor", "estimator")), "sensor",
                           doc="where the Kalman filter runs: at the sensor, which sends its "
                               "estimate, or at the estimator, which gets raw measurements")

    def checked(self, field: str, *, systems: int, state_dim: int, **fleet: Any
                ) -> SensingSection:
        """``C`` and ``R`` of the fleet's shape and of one output count."""
        C = check_measurement(f"{field}.C", np.eye(state_dim) if self.C is None else self.C,
                              systems=systems, state_dim=state_dim)
        check_measurement_noise(f"{field}.R", self.R, systems=systems, outputs=C.shape[-2])
        return self
