"""A detection method of another package: a one-sided CUSUM that looks only for larger
residuals (a covariance scaled up by ``ratio``), spending the whole false-alarm rate on
that side; calibrated by commsched's own helpers, run by both engines' detector stage."""

from commsched.detection import DetectionMethod
from commsched.detection.cusum import cusum_references


class UpperCusum(DetectionMethod):
    shares = (1.0, 0.0)          # the lower side never alarms

    def __init__(self, ratio=3.0):
        self.ratio = float(ratio)

    def references(self, state_dim):
        return cusum_references(state_dim, self.ratio)[0], 0.0

    def describe(self):
        return {"ratio": self.ratio}


def make(*, ratio=3.0) -> UpperCusum:
    return UpperCusum(ratio)
