"""Change detection at the sensors and re-identification: adaptation without an oracle.

The paper assumes that a change of the dynamics is known and the new model given. Here each
sensor finds out by itself (``docs/semantics.md``, Sec. 8):

**Detector.** The sensor sees its state every step, so it sees the one-step residual of its
current model ``(A_d, Sigma_d, mu_d)``,

.. math::

    r_i(k) = x_i(k+1) - A_{d,i} x_i(k), \\qquad
    s_i(k) = (r_i(k) - \\mu_{d,i})' \\Sigma_{d,i}^{-1} (r_i(k) - \\mu_{d,i}),

which is chi-square with ``n`` degrees of freedom while the model holds. A two-sided CUSUM
on ``s`` (the log-likelihood ratio of a covariance scaled by ``shift`` up or down) raises an
alarm when either side crosses its threshold; a change of ``A`` or of the noise mean shows
as larger residuals, so the upper side sees it too. The thresholds are calibrated by that
known distribution (a Markov-chain evaluation of the average run length, Brook and Evans
1972), each side to twice the average run length ``1 / false_alarm_rate``.

**Sensors that measure** (``[sensing]``) see their filters' estimates instead of their
states; the residual of the estimate is ``K nu``, and ``s`` is the filter's normalised
innovation ``nu' S^-1 nu``, chi-square with ``p`` degrees of freedom
(:mod:`.innovations`; ``docs/semantics.md``, Sec. 10.7).

**Re-identification.** An alarm opens a window: the next ``window`` transitions of that
system, during which its detector waits and its sensor accumulates the window's sufficient
statistics. When it is complete, least squares
(:func:`commsched.identification.fit_sums`) and three tests sharing ``test_level`` decide:
if the window rejects the current ``A`` (Wilks' test), the model is refitted (``A``,
``Sigma``, ``mu``); else if it rejects the noise scale or mean, the covariance is rescaled
(and the mean replaced); else the alarm is dismissed and nothing changes. Most dismissals
are decided where the window completes (:func:`dismissals`, in both engines' stages). A
window too short or too poor for a well-posed fit is extended by another ``window``
steps, with a :class:`~commsched.errors.DetectionWarning`.

**Announcement.** The sensor's detector uses a new model at once; the remote estimator
only when the model has arrived: it takes the place of the state in that system's next
``m`` delivered messages (``m = ceil(numbers / n)`` for ``announcement = "auto"``), which
do not reset the error. Until then sensor and estimator predict with the old model.

The detector and the re-identification see only the plant's states, so they are the same
for every policy of a simulation (common random numbers); only the announcements depend on
the policy. Both engines run this module's stages with the same floating-point operations
in the same order (the compiled one in :mod:`commsched._fast.detection`).

The package's modules, lowest first: :mod:`.cusum` (the CUSUM's design and the
calibration of its thresholds), :mod:`.methods` (detection methods: the registered
component that designs the detector), :mod:`.settings` (the ``[detection]`` table),
:mod:`.innovations` (the statistic of measuring sensors' filters),
:mod:`.windows` (the window tests and their distributions), :mod:`.trajectory` (the plant's
states), :mod:`.calibration` (calibration by simulation), :mod:`.analysis` (alarms
classified, the summary's block), :mod:`.bank`, :mod:`.pool` and :mod:`.announcements` (the
sensors, their windows, the estimators' models), and :mod:`.run` (:class:`DetectionRun`,
one simulation's detection, a facade over those three).
"""

from .analysis import DetectionLog, declared_changes, detection_delays, detection_statistics
from .bank import FLAG, POOLED, WINDOW, ModelPool, SensorBank
from .calibration import calibrate_by_simulation, changeless_plant
from .cusum import CusumDesign, cusum_design, cusum_run_length
from .methods import (
    Cusum,
    DetectionMethod,
    detection_methods,
    make_detector,
    register_detector,
)
from .pool import CHUNK_SLOTS, REGION_SYSTEMS, WindowPool
from .run import DetectionRun, run_detectors
from .settings import (
    CALIBRATIONS,
    CHANGES,
    DETECTION_METHODS,
    RATE_RANGE,
    DetectionSettings,
    detected,
)
from .trajectory import state_trajectory
from .windows import (
    DISMISSED,
    OUTCOMES,
    POSTPONED,
    REFINED,
    REFITTED,
    RESCALED,
    ChiSquareNull,
    SimulatedNull,
    WindowOutcome,
    dismissals,
    select_models,
)

__all__ = ["CALIBRATIONS", "CHANGES", "CHUNK_SLOTS", "DETECTION_METHODS", "DISMISSED", "FLAG",
           "OUTCOMES", "POOLED", "POSTPONED", "RATE_RANGE", "REFINED", "REFITTED",
           "REGION_SYSTEMS", "RESCALED", "WINDOW", "ChiSquareNull", "Cusum", "CusumDesign",
           "DetectionLog", "DetectionMethod", "DetectionRun", "DetectionSettings", "ModelPool",
           "SensorBank", "SimulatedNull", "WindowOutcome", "WindowPool", "calibrate_by_simulation",
           "changeless_plant", "cusum_design", "cusum_run_length", "declared_changes", "detected",
           "detection_delays", "detection_methods", "detection_statistics", "dismissals",
           "make_detector", "register_detector", "run_detectors", "select_models",
           "state_trajectory"]
