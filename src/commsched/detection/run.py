"""One simulation's change detection: :class:`DetectionRun`, a facade over the sensor bank
(:mod:`.bank`), the window pool (:mod:`.pool`) and the estimators' announcements
(:mod:`.announcements`), with the numpy form of the sensors' stage and the Python step that
opens and closes windows and re-identifies, for both engines."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import DetectionWarning, check_int
from ..policies.base import detects_changes, reacts_to_models
from ..seeding import as_seed_sequence, child_seeds, make_rng
from ..systems.base import Plant, SystemParameters
from .analysis import DetectionLog, declared_changes, detection_delays, detection_statistics
from .announcements import Announcements
from .bank import FLAG, WINDOW, SensorBank
from .calibration import calibrate_by_simulation
from .pool import WindowPool
from .settings import DetectionSettings
from .trajectory import propagate_states, state_trajectory
from .windows import (
    DISMISSED,
    POSTPONED,
    REFINED,
    REFITTED,
    RESCALED,
    ChiSquareNull,
    dismissal_limits,
    dismissals,
    select_models,
)

__all__ = ["DetectionRun", "run_detectors"]


def _part(component: str, name: str, doc: str) -> property:
    """An attribute of the run that is one of its component's (the kernels read it)."""
    return property(lambda self: getattr(getattr(self, component), name), doc=doc)


class DetectionRun:
    """The sensors' detectors, windows and models, and each detecting policy's estimator
    models and announcements, over one simulation.

    Both engines drive it step by step (:func:`commsched.simulate`): the numpy engine calls
    :meth:`consume`, :meth:`save_errors`, :meth:`correct` and :meth:`detect`; the compiled
    engine does the same inside its kernels on the arrays held here. After each step,
    :meth:`finish_step` opens and closes windows, re-identifies and completes
    announcements, in Python, for both.

    It holds three parts: ``bank`` (:class:`~.bank.SensorBank`: the sensors' states, CUSUM
    sums and detector models), ``windows`` (:class:`~.pool.WindowPool`: the windows that
    collect data after an alarm) and ``announcements``
    (:class:`~.announcements.Announcements`: each policy's estimator models), and the
    record of what happened, ``log`` (:class:`~.analysis.DetectionLog`).

    Notes
    -----
    The arrays, with their shapes for ``R`` runs, ``N`` systems and ``P`` policies:
    sensor : (n + 2, R, N) the states ``x(k)`` (``x``, the first ``n``, an (R, N, n) view)
    and the CUSUM sums (``g``, upper and lower, an (R, N, 2) view); alarm : (R, N) uint8,
    set by the stage; det_id, det_status : (R, N) the detector's model (-1: the model of
    step 0, else a pool row) and its bits (``FLAG``, ``POOLED``, ``WINDOW``); est_id,
    est_flag, pending : (P, R, N) each policy's estimator's model, whether its ``A`` differs
    from the plant's, and the messages its announcement still needs; window_slot,
    window_start, window_length, window_stage, window_sums, events: the window pool's
    arrays; thresholds: the CUSUM's ``[reference_up, threshold_up, reference_low,
    threshold_low]``; limits: the dismissals' critical values.
    """

    sensor = _part("bank", "sensor", "States and CUSUM sums, (n + 2, R, N).")
    x = _part("bank", "x", "States ``x(k)``, an (R, N, n) view of ``sensor``.")
    g = _part("bank", "g", "CUSUM sums, an (R, N, 2) view of ``sensor``.")
    alarm = _part("bank", "alarm", "Alarms raised by the stage, (R, N) uint8.")
    det_id = _part("bank", "det_id", "Each detector's model (-1: of step 0), (R, N).")
    det_status = _part("bank", "det_status", "Each detector's bits, (R, N) uint8.")
    det_flag = _part("bank", "det_flag", "Whether a detector's A differs, (R, N).")
    pool = _part("bank", "pool", "The re-identified models.")
    A0 = _part("bank", "A0", "Transition matrices of step 0, (1 or N, n, n).")
    covariance0 = _part("bank", "covariance0", "Noise covariances of step 0, (N, n, n).")
    mean0 = _part("bank", "mean0", "Noise means of step 0, (N, n).")
    isotropic = _part("bank", "isotropic", "Whether the covariances of step 0 are scalar.")
    inverse_std0 = _part("bank", "inverse_std0", "Inverse standard deviations (1 or N).")
    whitening0 = _part("bank", "whitening0", "Inverse Cholesky factors of step 0.")
    has_mean0 = _part("bank", "has_mean0", "Whether a noise mean of step 0 is non-zero.")
    oracle_A = _part("bank", "oracle_A", "The plant's transition matrices now.")
    window_slot = _part("windows", "slot", "Each sensor's window slot or -1, (R, N).")
    window_start = _part("windows", "start", "Each window's first step, (W,).")
    window_length = _part("windows", "length", "Each window's transitions, (W,).")
    window_stage = _part("windows", "stage", "1: a first window, 2: refining, (W,).")
    window_sums = _part("windows", "sums", "Each window's sufficient statistics.")
    events = _part("windows", "events", "Events of complete windows, (R, N) uint8.")
    detecting = _part("announcements", "detecting", "Which policies detect, (P,).")
    est_id = _part("announcements", "est_id", "Each estimator's model, (P, R, N).")
    est_flag = _part("announcements", "est_flag", "Whether its A differs, (P, R, N).")
    pending = _part("announcements", "pending", "Messages an announcement still needs.")

    def __init__(self, plant: Plant, settings: DetectionSettings, policies: Sequence[Any],
                 *, runs: int, steps: int) -> None:
        self.settings = settings
        self.runs, self.steps = runs, steps
        N, n = plant.systems, plant.state_dim
        self.systems, self.state_dim = N, n
        self.plant = plant
        self.bank = SensorBank(plant, runs)
        self.windows = WindowPool(runs, N, n)
        self.announcements = Announcements(
            self.bank, np.array([detects_changes(p) for p in policies], dtype=bool))
        self.log = DetectionLog(runs)
        self.null: Any = ChiSquareNull()
        self.calibration_report: dict[str, Any] = {}
        self.method = settings.detector()
        # The statistic's degrees of freedom: n, or p for sensors that measure p < n
        # outputs (their filters' normalised innovations).
        self.rank = rank = self.bank.rank
        if settings.calibration == "simulation":
            systems = np.arange(N)
            _, _, mean, whitening = self.bank.models(np.full(N, -1), systems)
            self.design, self.null, self.calibration_report = calibrate_by_simulation(
                plant, settings, self.bank.model_A(np.full(N, -1), systems), mean, whitening,
                self.method, rank=rank)
        else:
            self.design = self.method.design(rank, settings.false_alarm_rate)
        self.thresholds = self.design.array
        self.limits = dismissal_limits(self.null, settings.window, n, settings.test_level,
                                       rank)
        self.notify: dict[int, np.ndarray] = {}
        # Sensors whose estimators hold a provisional model while their window collects.
        self._provisional = np.zeros((runs, N), dtype=bool)

    def start_step(self, step: int) -> None:
        """At a change step the plant's ``A`` changes: recompute which models differ."""
        everyone = self.bank.start_step(step)
        if everyone is not None:
            self.announcements.start_step(everyone)

    # -- the numpy engine's stages -------------------------------------------------------
    def consume(self, delivered: np.ndarray) -> np.ndarray:
        """Announcements: a delivered message of a system whose estimator still awaits
        model parts carries one (and no state). Returns the deliveries of states."""
        return self.announcements.consume(delivered)

    def save_errors(self, error: np.ndarray) -> dict[int, np.ndarray]:
        """The errors ``e(k)`` (numpy layout (n, P, R, N)) of the estimators whose model
        differs from the plant's, before the reset."""
        return self.announcements.save_errors(error)

    def correct(self, advanced: np.ndarray, saved: dict, state_delivered: np.ndarray,
                reset: str) -> None:
        """Add ``(A(k) - A_model) (x(k) - (1 - d) e(k))`` to the propagated errors of
        estimators whose model differs from the plant's (:meth:`Announcements.correct`)."""
        self.announcements.correct(advanced, saved, state_delivered, reset)

    def detect(self, step: int, w: np.ndarray, following: np.ndarray | None = None) -> None:
        """The detectors' step on the residuals ``w(k)`` (R, N, n): the model's residual,
        its normalised squared norm, the CUSUM, alarms; the states move to ``x(k+1)``
        (``following``, or by the model) and open windows record them."""
        x, n = self.x, self.state_dim
        r = w.copy()
        rows, cols = np.nonzero(self.det_status & FLAG)
        if rows.size:
            D = self.bank.oracle_rows(cols) - self.bank.model_A(self.det_id[rows, cols], cols)
            xs = x[rows, cols]
            c = D[:, :, 0] * xs[:, None, 0]
            for m in range(1, n):
                c += D[:, :, m] * xs[:, None, m]
            r[rows, cols] = w[rows, cols] + c
        u = r - self.mean0 if self.has_mean0 else r
        if self.isotropic:
            z = u * self.inverse_std0[:, None]
        else:
            z = np.empty_like(u)
            T = self.whitening0
            for j in range(n):
                acc = T[:, j, 0] * u[..., 0]
                for m in range(1, j + 1):
                    acc += T[:, j, m] * u[..., m]
                z[..., j] = acc
        s = z[..., 0] * z[..., 0]
        for j in range(1, n):
            s += z[..., j] * z[..., j]
        rows, cols = np.nonzero(self.det_id >= 0)
        if rows.size:
            ids = self.det_id[rows, cols]
            u = r[rows, cols] - self.pool.mean[ids]
            T = self.pool.whitening[ids]
            zz = np.empty_like(u)
            for j in range(n):
                acc = T[:, j, 0] * u[:, 0]
                for m in range(1, j + 1):
                    acc += T[:, j, m] * u[:, m]
                zz[:, j] = acc
            ss = zz[:, 0] * zz[:, 0]
            for j in range(1, n):
                ss += zz[:, j] * zz[:, j]
            s[rows, cols] = ss
        # A sensor collecting a window waits: it tests again with the model that follows.
        k_up, h_up, k_low, h_low = self.thresholds
        testing = self.window_slot < 0
        up = self.g[..., 0] + s - k_up
        up = np.where(up > 0, up, 0.0)
        low = self.g[..., 1] + k_low - s
        low = np.where(low > 0, low, 0.0)
        alarm = ((up > h_up) | (low > h_low)) & testing
        # An alarm leaves its step's statistic in the upper sum, the evidence that
        # finish_step reads (and clears) for a provisional model.
        self.g[..., 0] = np.where(testing & ~alarm, up, np.where(alarm, s, 0.0))
        self.g[..., 1] = np.where(testing & ~alarm, low, 0.0)
        self.alarm[alarm] = 1
        if following is None:
            following = propagate_states(self.oracle_A, x, w)
        rows, cols = np.nonzero(self.window_slot >= 0)
        if rows.size:
            # Each open window takes the transition (x(k), x(k+1)), in the compiled
            # stage's order.
            slot = self.window_slot[rows, cols]
            before, after = x[rows, cols], following[rows, cols]
            sums = self.window_sums
            for block, (left, right) in enumerate(((before, before), (before, after),
                                                   (after, after))):
                for a in range(n):
                    for b in range(n):
                        column = block * n * n + a * n + b
                        sums[slot, column] = sums[slot, column] + left[:, a] * right[:, b]
            for a in range(n):
                sums[slot, 3 * n * n + a] = sums[slot, 3 * n * n + a] + before[:, a]
                sums[slot, 3 * n * n + n + a] = sums[slot, 3 * n * n + n + a] + after[:, a]
            complete = step + 1 - self.window_start[slot] == self.window_length[slot]
            if complete.any():
                self._judge(rows[complete], cols[complete], slot[complete])
        self.x[...] = following

    def _judge(self, rows: np.ndarray, cols: np.ndarray, slots: np.ndarray) -> None:
        """Events of windows complete at this step (the compiled stage's
        ``_verdict``): first windows of the configured length are dismissed here when their
        tests pass; the rest are left to :meth:`finish_step`."""
        verdict = np.full(rows.size, 2, dtype=np.uint8)
        mine = (self.window_stage[slots] == 1) & (self.window_length[slots] == self.limits[4])
        if mine.any():
            ids = self.det_id[rows[mine], cols[mine]]
            A, _, mean, whitening = self.bank.models(ids, cols[mine])
            verdict[mine] = dismissals(self.window_sums[slots[mine]], A, whitening, mean,
                                       int(self.limits[4]), self.limits)
        self.events[rows, cols] = verdict


    # -- after every step (both engines) -----------------------------------------------
    def finish_step(self, step: int) -> dict[int, np.ndarray]:
        """Record the step's alarms, open and close windows, re-identify, complete
        announcements. Returns, per policy, the runs whose estimators took a new model
        (in force from ``step + 1``)."""
        notify: dict[int, list[np.ndarray]] = {}
        # Announcements completed during this step.
        self.announcements.complete_step(step, notify)
        # Alarms.
        # (A comparison first: flatnonzero of a bool array is far quicker than of uint8.)
        flat = np.flatnonzero(self.alarm.ravel() != 0)
        if flat.size:
            rows, cols = np.divmod(flat, self.systems)
            self.alarm.ravel()[flat] = 0
            self.log.alarms.append((rows, cols, step + 1))
            # The alarm's step left its statistic in the upper sum.
            evidence = self.g[rows, cols, 0]
            self.g[rows, cols, 0] = 0.0
            opening = self.window_slot[rows, cols] < 0
            if opening.any():
                rows, cols, evidence = rows[opening], cols[opening], evidence[opening]
                self._open(step + 1, rows, cols)
                if self.settings.provisional and self.detecting.any():
                    self._announce_provisional(step, rows, cols, evidence, notify)
        # Windows complete with this step's state: dismissed by the stage, or decided here.
        flat = np.flatnonzero(self.events.ravel() != 0)
        if flat.size:
            rows, cols = np.divmod(flat, self.systems)
            kinds = self.events.ravel()[flat]
            self.events.ravel()[flat] = 0
            slots = self.window_slot[rows, cols]
            dismissed = kinds == 1
            if dismissed.any():
                self._finish_windows(step, slots[dismissed], rows[dismissed],
                                     cols[dismissed], np.full(int(dismissed.sum()),
                                                              DISMISSED), notify)
            if not dismissed.all():
                self._close(step, slots[~dismissed], notify)
        return {p: np.unique(np.concatenate(runs)) for p, runs in notify.items()}

    def _announce_provisional(self, step: int, rows: np.ndarray, cols: np.ndarray,
                              evidence: np.ndarray, notify: dict) -> None:
        """The estimators of sensors ``(rows, cols)``, which alarmed at ``step`` with the
        statistic ``evidence`` (``s``), take a provisional model where the evidence is
        strong: an upward alarm whose one-step scale ``s / rank`` is at least ``shift^2``
        gets the model in force with its covariance times ``s / rank``. One number,
        announced as a rescaled covariance is. (A change large enough to
        matter to a scheduler shows on its first step; fewer false alarms' steps do. A
        downward alarm's evidence is many small steps, and it waits for its window.)"""
        shift = self.settings.shift
        scale = evidence / self.rank
        strong = (evidence > self.thresholds[0]) & (scale >= shift * shift)
        if not strong.any():
            return
        rows, cols, scale = rows[strong], cols[strong], scale[strong]
        ids = self.det_id[rows, cols]
        A, covariance, mean, whitening = self.bank.models(ids, cols)
        model = self.pool.add(A, whitening / np.sqrt(scale)[:, None, None], mean,
                              covariance * scale[:, None, None])
        self.announcements.announce(step, rows, cols, model, self._one_number(rows.size),
                                    notify)
        self._provisional[rows, cols] = True

    def _one_number(self, count: int) -> np.ndarray:
        """The messages of ``count`` announcements of one number each (a scale)."""
        return np.full(count, self.settings.messages(1, self.state_dim), dtype=np.int64)

    def _open(self, start: int, rows: np.ndarray, cols: np.ndarray) -> None:
        self.windows.open(start, rows, cols, self.settings.window, self.det_id[rows, cols])
        self.det_status[rows, cols] |= WINDOW

    def _close(self, step: int, slots: np.ndarray, notify: dict) -> None:
        settings = self.settings
        windows = self.windows
        rows, cols = windows.owner[slots, 0], windows.owner[slots, 1]
        lengths = windows.length[slots]
        stages = windows.stage[slots]
        kinds = np.empty(slots.size, dtype=np.int64)
        moved = np.zeros(slots.size, dtype=bool)
        changed = np.zeros(slots.size, dtype=bool)
        for stage, L in {(int(a), int(b)) for a, b in zip(stages, lengths)}:
            members = np.flatnonzero((lengths == L) & (stages == stage))
            r, i, s = rows[members], cols[members], slots[members]
            # The model in force when the window opened: the one that is tested, and the
            # base of a refinement (whose first model replaced it since).
            base = windows.base[s]
            A, covariance, mean, whitening = self.bank.models(base, i)
            if stage == 1:
                # With a refinement to come, a change of A is refitted from the long
                # window only: a short one gives a rescaled interim model.
                outcome = select_models(windows.sums[s], L, A, covariance, mean,
                                        whitening, settings.test_level,
                                        refit=settings.refine_window <= L, null=self.null,
                                        rank=self.rank)
            else:
                outcome = select_models(windows.sums[s], L, A, covariance, mean,
                                        whitening, settings.test_level,
                                        decided=windows.decided[s],
                                        moved=windows.moved[s], rank=self.rank)
            kinds[members] = outcome.kind
            moved[members] = outcome.moved
            changed[members] = outcome.transition_changed
            new = np.flatnonzero(outcome.kind >= RESCALED)
            if new.size:
                model = self.pool.add(outcome.A[new], outcome.whitening[new],
                                      outcome.mean[new], outcome.covariance[new])
                self._adopt(step, r[new], i[new], model, outcome.numbers[new], notify)
        first = stages == 1
        postponed = first & (kinds == POSTPONED)
        if postponed.any():
            if self.log.postponed_first is None:
                j = int(np.flatnonzero(postponed)[0])
                self.log.postponed_first = (int(rows[j]), int(cols[j]), step + 1,
                                            int(lengths[j]))
            windows.length[slots[postponed]] += settings.window
        refine = first & (kinds >= RESCALED) & (settings.refine_window > lengths)
        if refine.any():
            grow = slots[refine]
            windows.stage[grow] = 2
            windows.length[grow] = settings.refine_window
            windows.decided[grow] = np.where(changed[refine], REFITTED, kinds[refine])
            windows.moved[grow] = moved[refine]
        done = ~(postponed | refine)
        logged = np.where(first, kinds, np.where(kinds >= RESCALED, REFINED, DISMISSED))
        if not done.all():
            self.log.windows.append((rows[~done], cols[~done], logged[~done], step + 1,
                                     windows.start[slots[~done]].copy()))
        self._finish_windows(step, slots[done], rows[done], cols[done], logged[done],
                             notify)


    def _finish_windows(self, step: int, slots: np.ndarray, rows: np.ndarray,
                        cols: np.ndarray, logged: np.ndarray, notify: dict) -> None:
        """Log and free finished windows; their sensors test again from the next step.
        The estimators of a dismissed alarm's provisional model return to the sensor's."""
        revert = self._provisional[rows, cols] & (logged == DISMISSED)
        if revert.any():
            r, c = rows[revert], cols[revert]
            self.announcements.announce(step, r, c, self.det_id[r, c],
                                        self._one_number(r.size), notify)
        self._provisional[rows, cols] = False
        starts = self.windows.release(slots, rows, cols)
        self.log.finished(rows, cols, logged, step, starts)
        self.det_status[rows, cols] &= ~np.uint8(WINDOW)

    def _adopt(self, step: int, rows: np.ndarray, cols: np.ndarray, model: np.ndarray,
               numbers: np.ndarray, notify: dict) -> None:
        """The sensor takes its new model at once; each detecting policy's estimator
        after the announcement (in place of a provisional one)."""
        self.bank.adopt(rows, cols, model)
        self._provisional[rows, cols] = False
        messages = np.array([self.settings.messages(int(c), self.state_dim)
                             for c in numbers], dtype=np.int64)
        self.announcements.announce(step, rows, cols, model, messages, notify)

    def estimator_models(self, policy: int, run: int) -> SystemParameters:
        """The models policy ``policy``'s estimators of run ``run`` predict with now
        (what its scheduler knows): ``A``, covariance and mean per system."""
        return self.announcements.estimator_models(policy, run)

    def tell(self, step: int, changed: dict[int, np.ndarray], policies: Sequence[Any],
             states: list) -> list[int]:
        """Tell the policies that react to re-identified models (``reidentified()``) which
        of their runs took new models, in force from ``step`` (``changed``, as
        :meth:`finish_step` returns it); ``states`` holds their new states. Returns the
        policies told (the same for both engines)."""
        told = []
        for p, runs in changed.items():
            if reacts_to_models(policies[p]):
                states[p] = policies[p].reidentified(
                    step, runs, lambda run, p=p: self.estimator_models(p, run), states[p])
                told.append(p)
        return told

    def open_windows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Runs, systems and start steps of the windows open now."""
        return self.windows.open_windows()

    def finish(self) -> None:
        """Warn once about postponed re-identifications."""
        if self.log.postponed_first is None:
            return
        count = int(sum(int(np.sum(kinds == POSTPONED)) for _, _, kinds, _, _
                        in self.log.windows))
        run, system, step, length = self.log.postponed_first
        warnings.warn(
            f"{count} re-identification(s) postponed: a window of data was too short or too "
            f"poor for a well-posed least-squares fit (first: system {system} of run {run} "
            f"at step {step}, {length} steps for n = {self.state_dim}; a fit needs at least "
            f"{2 * self.state_dim} steps with regressors of full rank); each was extended "
            f"by detection.window = {self.settings.window} steps", DetectionWarning,
            stacklevel=3)

    # -- the report ----------------------------------------------------------------------
    def report(self, names: Sequence[str]) -> dict[str, Any]:
        """The ``detection`` block of ``summary.json``: per detecting policy, the
        detection of every declared change, false alarms, re-identifications and what
        announcing the models cost."""
        shared = detection_statistics(self, declared_changes(self.plant))
        out = {}
        for p in np.flatnonzero(self.detecting):
            out[names[p]] = {**shared,
                             "announcements": self.announcements.report(int(p), self.steps)}
        return out

    def per_run(self) -> dict[str, Any]:
        """Per run, the detection delays of every declared change and the false alarms
        (:func:`~commsched.detection.analysis.detection_delays`): ``{"changes": [{"step",
        "systems", "delays" (R, M)}], "false_alarms_per_1000_system_steps": (R,)}``, what a
        sweep stores per run."""
        changes = declared_changes(self.plant)
        delays, false = detection_delays(self, changes)
        return {"changes": [{"step": int(step), "systems": [int(i) for i in members],
                             "delays": values}
                            for (step, members), values in zip(changes, delays, strict=True)],
                "false_alarms_per_1000_system_steps": false}


# -- detectors without policies (the operating characteristic) ------------------------------

def run_detectors(plant: Plant, settings: Sequence[DetectionSettings], *, runs: int,
                  steps: int, seed: int | np.random.SeedSequence = 0) -> list[dict[str, Any]]:
    """Run only the sensors' detectors and re-identification, for several settings.

    The plant's trajectory is drawn once (as :func:`commsched.simulate` draws it for the
    same seed, so the alarms are those of a simulation with a detecting policy) and every
    setting runs on it. Returns :func:`detection_statistics` per setting.

    Parameters
    ----------
    plant : Plant
    settings : sequence of DetectionSettings
    runs, steps : int
    seed : int or SeedSequence
    """
    runs = check_int("runs", runs, minimum=1)
    steps = check_int("steps", steps, minimum=1)
    noise_seed = child_seeds(as_seed_sequence(seed), 3)[0]
    trajectory = [(w, following) for _, w, following
                  in state_trajectory(plant, runs, steps, make_rng(noise_seed))]
    changes = declared_changes(plant)
    out = []
    for setting in settings:
        run = DetectionRun(plant, setting, [], runs=runs, steps=steps)
        for k, (w, following) in enumerate(trajectory):
            run.start_step(k)
            run.detect(k, w, following)
            run.finish_step(k)
        run.finish()
        out.append(detection_statistics(run, changes))
    return out
