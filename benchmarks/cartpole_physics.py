"""Throughput of the MuJoCo cart-pole fleet: cart-pole physics steps per second.

One "cart-pole physics step" is one cart advanced by one MuJoCo time step; the controller
(LQR plus sine plus noise, vectorised over all carts with numpy) is in the loop. Two loops
are timed for each fleet size:

``fleet``
    the plant's own simulation, :meth:`CartPoleFleet.residuals` (what the engine runs):
    the controller acts once per controller period (10 physics steps at the defaults,
    advanced by one ``mj_step(..., nstep)`` call), and the residuals are computed; the
    one-off model compilation of each simulation is not timed;
``every-step``
    a bare loop that recomputes the control at every physics step (``mj_step`` once per
    physics step), the worst case for the Python overhead.

Run: ``python benchmarks/cartpole_physics.py [--seconds 3]``. The target is at least 4e5
steps/s for 1000 carts on a 2-core machine.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from commsched.systems.cartpole import CartPoleFleet, CartPolePhysics


def fleet_rate(systems: int, runs: int, seconds: float) -> float:
    """Cart-pole physics steps per second of the plant's simulation (no settling)."""
    fleet = CartPoleFleet(systems=systems, settle_steps=0)
    fleet.parameters(0)  # identify first: its time is not part of the simulation's
    steps = 200
    best = 0.0
    deadline = time.perf_counter() + seconds
    while True:
        residuals = fleet.residuals(runs, steps, np.random.Generator(np.random.SFC64(0)))
        next(residuals)  # compiles the model (0.26 s for 1000 carts), once per simulation
        start = time.perf_counter()
        for _ in residuals:
            pass
        elapsed = time.perf_counter() - start
        best = max(best, runs * systems * (steps - 1) * fleet.substeps / elapsed)
        if time.perf_counter() > deadline:
            return best


def every_step_rate(carts: int, seconds: float) -> float:
    """Cart-pole physics steps per second with the controller at every physics step."""
    fleet = CartPoleFleet(systems=1)
    physics = CartPolePhysics(carts, fleet.constants, fleet.physics_timestep)
    rng = np.random.default_rng(0)
    physics.set_state(rng.normal(0.0, 0.02, size=(carts, 4)))
    gain = fleet.gain
    phase = rng.uniform(0, 2 * np.pi, carts)
    omega = 2 * np.pi * 1.0 * fleet.physics_timestep
    steps = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            force = -(physics.state() @ gain) + 5.0 * np.sin(omega * steps + phase)
            physics.set_motor_force(force)
            physics.step()
            steps += 1
    elapsed = time.perf_counter() - start
    assert np.abs(physics.pole_angle()).max() < 0.5, "poles fell: the benchmark is invalid"
    return carts * steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0,
                        help="time per measurement (default 3)")
    args = parser.parse_args()
    print(f"{'carts':>6} {'loop':>11} {'steps/s':>12}")
    for systems, runs in ((20, 1), (20, 50)):
        rate = fleet_rate(systems, runs, args.seconds)
        print(f"{systems * runs:>6} {'fleet':>11} {rate:>12.3e}")
    for carts in (20, 1000):
        rate = every_step_rate(carts, args.seconds)
        print(f"{carts:>6} {'every-step':>11} {rate:>12.3e}")


if __name__ == "__main__":
    main()
