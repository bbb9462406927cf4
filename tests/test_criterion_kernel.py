"""The simulation criterion's compiled path against its numpy path.

``simulation_criterion_batch`` simulates its batch on the compiled engine's own kernels
where it can (:func:`commsched._fast.driver.simulate_models`). They must reproduce the
numpy engine: the same noise, the same errors and transmissions, hence the same per-run
means up to the order of the sums over systems, and the same choices.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_covariances, random_matrices

from commsched import bounds, criteria
from commsched.channels import Bernoulli, Ideal
from commsched.errors import DivergenceWarning
from commsched.policies.schedulers import Predictive, RoundRobin
from commsched.systems import SystemParameters

driver = pytest.importorskip("commsched._fast.driver")
pytestmark = pytest.mark.skipif(not driver.available(), reason="numba is not available")

REPLICATES = 4
HORIZON = 40


def _models(seed: int, count: int, systems: int, n: int, *, shared: bool, noise: str,
            with_mean: bool) -> list[SystemParameters]:
    """``count`` random models; ``noise`` is "isotropic", "full" or "mixed" (one model in
    three with a full covariance)."""
    rng = np.random.default_rng(seed)
    models = []
    for m in range(count):
        if shared:
            A = random_matrices(rng, 1, n, 0.95)[0]
        else:
            A = random_matrices(rng, systems, n, rng.uniform(0.5, 1.1, systems))
        full = noise == "full" or (noise == "mixed" and m % 3 == 1)
        if full:
            covariance = random_covariances(rng, systems, n, 0.05)
        else:
            covariance = rng.uniform(0.01, 0.2, systems)[:, None, None] * np.eye(n)
        mean = 0.1 * rng.normal(size=(systems, n)) if with_mean else np.zeros((systems, n))
        models.append(SystemParameters(A, covariance, mean))
    return models


def _seeds(count: int, seed: int = 5) -> list[np.random.SeedSequence]:
    return [np.random.SeedSequence(seed, spawn_key=(m,)) for m in range(count)]


def _both(models, delta, slots_periodic, slots_predictive, reset):
    """Per-run means (2, models, replicates) from the numpy engine and from the kernel."""
    systems = models[0].systems
    burn_in = max(1, min(HORIZON // 2, 2 * bounds.predictive_period(systems,
                                                                    slots_predictive)))
    schemes = [RoundRobin(slots_periodic, delta), Predictive(slots_predictive, delta)]
    seeds = _seeds(len(models))
    numpy_means, _ = criteria._run_means_numpy(
        criteria._ModelBatch(models, REPLICATES, burn_in, seeds), schemes, HORIZON, None,
        reset, traces=False)
    compiled_means = criteria._run_means_compiled(
        criteria._ModelBatch(models, REPLICATES, burn_in, seeds), schemes, HORIZON, reset)
    return numpy_means, compiled_means


BATCHES = [
    # systems, n, K_per, K_pred, shared A, noise, mean, reset
    (20, 4, 5, 2, False, "isotropic", False, "noise"),   # paper-synthetic's make-up
    (20, 4, 5, 2, True, "full", True, "zero"),
    (23, 4, 5, 3, False, "mixed", True, "noise"),        # K_per does not divide N
    (13, 3, 4, 3, True, "isotropic", True, "zero"),      # n != 4, K_per does not divide N
    (12, 2, 3, 2, False, "mixed", False, "zero"),
    (9, 4, 9, 9, False, "isotropic", False, "noise"),    # every system holds a slot
]


@pytest.mark.parametrize("systems, n, slots_periodic, slots_predictive, shared, noise, "
                         "with_mean, reset", BATCHES)
def test_the_kernel_gives_the_numpy_engines_per_run_means(systems, n, slots_periodic,
                                                          slots_predictive, shared, noise,
                                                          with_mean, reset):
    models = _models(systems + n, 5, systems, n, shared=shared, noise=noise,
                     with_mean=with_mean)
    numpy_means, compiled_means = _both(models, 0.1, slots_periodic, slots_predictive, reset)
    assert compiled_means.shape == (2, len(models), REPLICATES)
    np.testing.assert_allclose(compiled_means, numpy_means, rtol=1e-12, atol=0)


@pytest.mark.parametrize("noise", ["isotropic", "full"])
def test_the_noise_and_errors_are_the_same_numbers(noise):
    """Below 8 systems numpy sums a step's costs left to right as the kernel does (its
    pairwise summation starts at 8), so every per-run mean agrees to the last bit: the
    kernel draws the same noise and computes the same errors."""
    models = _models(2, 4, 7, 4, shared=False, noise=noise, with_mean=True)
    numpy_means, compiled_means = _both(models, 0.05, 3, 2, "noise")
    np.testing.assert_array_equal(compiled_means, numpy_means)


def _batch(models, delta, slots_periodic, slots_predictive, reset, monkeypatch, engine,
           objective="mean"):
    if engine == "numpy":
        monkeypatch.setenv("COMMSCHED_BACKEND", "numpy")
    else:
        monkeypatch.delenv("COMMSCHED_BACKEND", raising=False)
    return criteria.simulation_criterion_batch(
        models, delta, slots_periodic, slots_predictive, seeds=_seeds(len(models)),
        horizon=HORIZON, runs=REPLICATES, objective=objective, reset=reset)


@pytest.mark.parametrize("delta", [0.0, 0.05, 0.3, 1e300])
@pytest.mark.parametrize("reset", ["noise", "zero"])
def test_the_choices_and_details_agree(delta, reset, monkeypatch):
    """Both paths choose alike on models where either scheme wins; with ``delta = 1e300``
    nobody transmits, the schemes tie exactly and both paths keep round-robin."""
    models = [*_models(7, 6, 20, 4, shared=False, noise="mixed", with_mean=True),
              *_models(8, 6, 20, 4, shared=True, noise="isotropic", with_mean=False)]
    reference = _batch(models, delta, 5, 2, reset, monkeypatch, "numpy")
    compiled = _batch(models, delta, 5, 2, reset, monkeypatch, "compiled")
    assert [c for c, _ in compiled] == [c for c, _ in reference]
    for (_, ours), (_, theirs) in zip(compiled, reference, strict=True):
        assert ours.keys() == theirs.keys()
        for key in ("objective", "horizon", "runs", "burn_in"):
            assert ours[key] == theirs[key]
        for name in ("round-robin", "predictive"):
            assert ours[name].keys() == theirs[name].keys() == {"mean", "ci95"}
            np.testing.assert_allclose(ours[name]["mean"], theirs[name]["mean"], rtol=1e-12)
            np.testing.assert_allclose(ours[name]["ci95"], theirs[name]["ci95"], rtol=1e-12)
    if delta == 1e300:
        assert all(d["round-robin"]["mean"] == d["predictive"]["mean"] for _, d in compiled)
        assert {c for c, _ in compiled} == {"round-robin"}
    elif reset == "noise":
        assert {c for c, _ in reference} == {"round-robin", "predictive"}


@pytest.mark.filterwarnings("ignore:(overflow|invalid value):RuntimeWarning")
@pytest.mark.parametrize("scale, slots, overflow", [(1e60, 1, np.isnan),
                                                    (1e100, 2, np.isinf)])
def test_a_diverging_model_warns_and_compares_as_on_the_numpy_engine(scale, slots, overflow,
                                                                     monkeypatch):
    """Errors that overflow to inf, or on to NaN, are ranked, triggered and averaged as
    the numpy engine does them, and both paths warn at the same step."""
    models = _models(3, 3, 6, 2, shared=False, noise="isotropic", with_mean=False)
    A = np.array([[scale, -scale], [scale, scale]])
    models[1] = SystemParameters(A, models[1].covariance, models[1].mean)
    with pytest.warns(DivergenceWarning):
        numpy_means, compiled_means = _both(models, 0.1, slots, slots, "noise")
    assert overflow(numpy_means[:, 1]).all()
    np.testing.assert_allclose(compiled_means, numpy_means, rtol=1e-12, atol=0)
    results, messages = {}, {}
    for engine in ("numpy", "compiled"):
        with pytest.warns(DivergenceWarning) as record:
            results[engine] = _batch(models, 0.1, slots, slots, "noise", monkeypatch, engine)
        messages[engine] = sorted(str(w.message) for w in record
                                  if issubclass(w.category, DivergenceWarning))
    assert messages["compiled"] == messages["numpy"]
    assert [c for c, _ in results["compiled"]] == [c for c, _ in results["numpy"]]


def test_the_compiled_path_runs_where_it_applies(monkeypatch):
    monkeypatch.delenv("COMMSCHED_BACKEND", raising=False)
    assert criteria.compiled_criterion("mean", None, 20)
    assert criteria.compiled_criterion("mean", Ideal(), 20)
    assert criteria.compiled_criterion("mean", [(0, Ideal())], 20)
    assert not criteria.compiled_criterion("worst", None, 20)
    assert not criteria.compiled_criterion("mean", Bernoulli(0.1), 20)
    assert not criteria.compiled_criterion("mean", [(0, Ideal()), (5, Bernoulli(0.1))], 20)
    monkeypatch.setenv("COMMSCHED_BACKEND", "numpy")
    assert not criteria.compiled_criterion("mean", None, 20)


def test_the_worst_objective_and_a_lossy_channel_keep_the_numpy_engine(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the compiled path ran")

    monkeypatch.setattr(criteria, "_run_means_compiled", refuse)
    models = _models(4, 2, 8, 2, shared=True, noise="isotropic", with_mean=False)
    worst = _batch(models, 0.1, 2, 2, "noise", monkeypatch, "compiled", objective="worst")
    assert all("worst_system_mean" in d["predictive"] for _, d in worst)
    criteria.simulation_criterion_batch(models, 0.1, 2, 2, seeds=_seeds(2), horizon=HORIZON,
                                        runs=REPLICATES, channel=Bernoulli(0.2))


def test_invalid_arguments_are_refused_on_both_paths(monkeypatch):
    models = _models(4, 1, 8, 2, shared=True, noise="isotropic", with_mean=False)
    for engine in ("numpy", "compiled"):
        with pytest.raises(ValueError, match="reset"):
            _batch(models, 0.1, 2, 2, "later", monkeypatch, engine)
        with pytest.raises(ValueError, match="horizon"):
            criteria.simulation_criterion_batch(models, 0.1, 2, 2, seeds=_seeds(1),
                                                horizon=1)


def test_the_batch_runs_on_the_engines_own_kernels(monkeypatch):
    """No kernel of its own: the criterion's batch is the compiled engine's small-fleet
    kernel, one chunk of runs per model."""
    import commsched._fast as fast
    assert not hasattr(fast, "criterion")
    calls = []
    original = criteria.simulate_models
    assert original is driver.simulate_models

    def counting(*args, **kwargs):
        calls.append(args[0].shape[0])
        return original(*args, **kwargs)

    monkeypatch.setattr(criteria, "simulate_models", counting)
    models = _models(4, 3, 8, 2, shared=True, noise="isotropic", with_mean=False)
    _batch(models, 0.1, 2, 2, "noise", monkeypatch, "compiled")
    assert calls == [3]


def test_kernels_compile_in_another_process_while_the_engine_compiles_its_own(tmp_path):
    import fcntl
    import json
    import time

    import commsched as cs
    from commsched._fast import specialise
    made = tmp_path / "made"
    assert specialise.compile_elsewhere([("os", "makedirs", (str(made),))])
    deadline = time.monotonic() + 120
    while not made.is_dir() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert made.is_dir() and not specialise.compile_elsewhere([])
    # While one process compiles a kernel of a configuration, another cannot start to.
    configuration = specialise.Configuration(gusts=True, random_access=True)
    lock = specialise.cache_root() / specialise.sources_digest()[:20] / \
        f".{configuration.key}-probe.lock"
    with specialise.compiling(configuration, "probe"), open(lock) as other:
        with pytest.raises(BlockingIOError):
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    with open(lock) as other:
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    # The adaptive policy with detected changes names its criterion's kernels, as a call
    # another process can make (its arguments JSON).
    fleet = cs.LinearFleet(0.9 * np.eye(2), covariance=0.01, systems=10)
    context = cs.PolicyContext(plant=fleet, runs=2, steps=10)
    [(module, function, arguments)] = cs.Adaptive(3, 2, 0.05, changes="detected"
                                                  ).kernels_ahead(context)
    assert (module, function, arguments) == ("commsched.criteria", "compile_batch_kernels",
                                             (10, 2, 3, 2, 0.05, "noise"))
    assert json.loads(json.dumps(arguments)) == list(arguments)
    criteria.compile_batch_kernels(*arguments)
    assert cs.Adaptive(3, 2, 0.05, changes="detected",
                       criterion="bound").kernels_ahead(context) == []
