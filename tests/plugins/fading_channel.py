"""A channel of another package: the farther down the line a system sits, the likelier
its message is lost (``loss_i = base + slope * i / (N - 1)``), independently per message."""

import numpy as np

from commsched import ConfigError
from commsched.channels import Channel, IndependentLoss


class Fading(Channel):
    kind = "fading"

    def __init__(self, base=0.05, slope=0.3):
        self.base, self.slope = float(base), float(slope)
        if not (0.0 <= self.base and self.base + self.slope <= 1.0 and self.slope >= 0.0):
            raise ConfigError(f"channel.slope: expected base + slope in [0, 1], got "
                              f"{self.base} + {self.slope}")

    def lower(self, systems):
        return IndependentLoss(self.base + self.slope * np.linspace(0.0, 1.0, systems))

    def describe(self):
        return {"kind": self.kind, "base": self.base, "slope": self.slope}


def make(base=0.05, slope=0.3) -> Fading:
    return Fading(base, slope)
