"""The scenario registry: one ``default_config()`` per experiment; it feeds the CLI and the tests."""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

from .config import RunConfig
from .errors import UserError
from .model import PACKAGE_MODELS


def _goal(x=0.0, y=0.0, z=0.0, yaw=0.0):
    return (x, y, z, 0.0, 0.0, yaw) + (0.0,) * 6


def climb() -> RunConfig:
    """Experiment 1, "Climb, Move, Rotate, and Hover": from rest at the origin to (1, 1, 1) with
    yaw pi/2 and hover there. delta T = 0.25 s, horizon 4 periods (1 s), E = 100, rho = 1e-3 on
    all 12 variables, 100 s."""
    return RunConfig(scenario="climb", duration=100.0, control_period=0.25, horizon_steps=4,
                     ensemble=100, waypoints=(_goal(1.0, 1.0, 1.0, math.pi / 2),))


SQUARE = (_goal(0, 0, 1), _goal(1, 0, 1), _goal(1, 1, 1), _goal(0, 1, 1))


def waypoints() -> RunConfig:
    """Experiment 2, "Waypoint Following": the square (0,0,1) -> (1,0,1) -> (1,1,1) -> (0,1,1),
    repeated; the next waypoint becomes the goal when the 12-variable MAE < 1e-3.
    delta T = 0.125 s, horizon 8 periods (1 s), E = 100, rho = 1e-3 on all 12 variables, 100 s."""
    return RunConfig(scenario="waypoints", duration=100.0, control_period=0.125,
                     horizon_steps=8, ensemble=100, waypoints=SQUARE, switch_mae=1e-3)


def waypoints_relaxed() -> RunConfig:
    """Experiment 2 with the weak criterion rho = 0.015 on x and y (the paper's slipping path)."""
    rho = (0.015, 0.015) + (1e-3,) * 10
    return dataclasses.replace(waypoints(), scenario="waypoints-relaxed", rho=rho)


# --- the world is not the model (world.py): the controller's model stays the shipped one ------

def climb_payload() -> RunConfig:
    """Experiment 1 flown by a plant 20 % heavier than the controller's model (a payload)."""
    return dataclasses.replace(climb(), scenario="climb-payload", plant_scale={"mass": 1.2})


def hover_wind() -> RunConfig:
    """Hold (0, 0, 1) for 60 s in 3 m/s of mean wind along x with 0.5 m/s of turbulence
    (correlation length 10 m); the plant feels the model's drag, the controller does not."""
    hold = _goal(0.0, 0.0, 1.0)
    return RunConfig(scenario="hover-wind", duration=60.0, control_period=0.25,
                     horizon_steps=4, ensemble=100, initial_state=hold, waypoints=(hold,),
                     wind={"mean": [3.0, 0.0, 0.0], "turbulence": 0.5, "length_scale": 10.0})


def hover_wind_80hz() -> RunConfig:
    """hover-wind on the px4 sensor at 80 Hz with the ensemble filter: held within 2 cm RMS.

    Measured, filtered and controlled every 0.0125 s, the filter estimating the wind's wrench
    (a force walk of 0.5 N/sqrt(s) from a 0.5 N prior), a 1 s horizon of 10 knots, the goal
    every 0.025 s from 0.125 s on (the vehicle must tilt before it can move) and a tight rho.
    At hover-wind's 4 Hz no controller holds 2 cm on this sensor (docs/estimation.md: the LQG
    frontier)."""
    periods = 80
    goals = tuple(int(n >= 10 and n % 2 == 0) for n in range(1, periods + 1))
    return dataclasses.replace(
        hover_wind(), scenario="hover-wind-80hz", sensor_noise="px4", estimator="enkf",
        estimator_options={"force_rate": 0.5, "force_std": 0.5}, control_period=0.0125,
        forecast_max_dt=0.0125, horizon_steps=periods, control_knots=10, objective="trajectory",
        objective_indicators=goals, sigma0=0.05, rho=(3e-4,) * 3 + (3e-3,) * 9)


def waypoints_noisy() -> RunConfig:
    """Experiment 2 on the ``px4`` sensor preset. The flight plan switches on what the vehicle
    measures, so the switching MAE is 0.03, above the preset's noise floor (MAE ~0.02)."""
    return dataclasses.replace(waypoints(), scenario="waypoints-noisy", sensor_noise="px4",
                               switch_mae=0.03)


def hexa_rotor_out() -> RunConfig:
    """The hexarotor holds (0, 0, 1) for 40 s and loses rotor 0 completely at 20 s."""
    hold = _goal(0.0, 0.0, 1.0)
    return RunConfig(scenario="hexa-rotor-out", model=str(PACKAGE_MODELS / "hexarotor.xml"),
                     duration=40.0, control_period=0.25, horizon_steps=4, ensemble=100,
                     initial_state=hold, waypoints=(hold,),
                     rotor_failure={"rotor": 0, "time": 20.0, "efficiency": 0.0})


def hexa_rotor_out_80hz() -> RunConfig:
    """hexa-rotor-out at 80 Hz with the ensemble filter estimating every rotor's efficiency: the
    dead rotor held within 10 cm from 10 s after the failure.

    Measured, filtered and controlled every 0.0125 s, so that the body pitches at a quarter of
    the 20 Hz rate by the first analysis after the failure; a 0.5 s horizon in forecast steps of
    0.05 s. The yaw is free (rho 1e3 on psi): with rotor 0 dead the hover has rotor 3 at zero
    too and no yaw torque to spare. A yaw-rate tolerance of 0.05 rad/s keeps the spin from
    growing, roll and pitch get 1e-2 and the position 5e-4, for a fast return. The first guess
    perturbs every rotor and the posterior mean is kept in the range (``perturbation_basis``
    actuators, ``posterior_bounds`` project), so that rotor 3 can sit at zero while the others
    make up for it; the efficiencies walk at 0.03/sqrt(s) (docs/estimation.md)."""
    position, angles, rates, spin = 5e-4, 1e-2, 1e-2, 0.05
    rho = (position,) * 3 + (angles, angles, 1e3) + (1e-3,) * 3 + (rates, rates, spin)
    return dataclasses.replace(
        hexa_rotor_out(), scenario="hexa-rotor-out-80hz", estimator="enkf", estimate=("rotors",),
        obs_noise=1e-3, estimator_options={"rotor_rate": 0.03}, control_period=0.0125,
        horizon_steps=40, forecast_max_dt=0.05, rho=rho, perturbation_basis="actuators",
        posterior_bounds="project")


# --- trajectory tracking (references.py): every period of the horizon against the reference ----

def _tracking(name, trajectory, duration) -> RunConfig:
    """Climb's period and ensemble; a 2 s horizon (8 periods) of 8 piecewise-constant commands,
    every period against the reference (docs/tracking.md: 3.4 mm RMS on the circle, where the
    held command over climb's 1 s horizon gave 12.6 cm)."""
    return RunConfig(scenario=name, duration=duration, control_period=0.25, horizon_steps=8,
                     ensemble=100, trajectory=trajectory, objective="trajectory",
                     control_knots=8)


def figure8() -> RunConfig:
    """Track a figure-eight 2 m wide and 1 m deep at 1 m height, once every 12 s (up to
    0.74 m/s), yaw fixed, for two laps."""
    return _tracking("figure8", {"shape": "figure8", "size": 1.0, "period": 12.0}, 24.0)


def circle() -> RunConfig:
    """Track a circle of radius 1 m at 1 m height once every 6 s (1.05 m/s, 1.1 m/s^2), yaw
    along the path, for three laps."""
    return _tracking("circle", {"shape": "circle", "size": 1.0, "period": 6.0,
                                "yaw": "tangent"}, 18.0)


def helix() -> RunConfig:
    """Track a helix of radius 1 m climbing 0.25 m a turn, one turn every 8 s, for two turns."""
    return _tracking("helix", {"shape": "helix", "size": 1.0, "period": 8.0, "pitch": 0.25},
                     16.0)


SCENARIOS: dict[str, Callable[[], RunConfig]] = {
    "climb": climb,
    "waypoints": waypoints,
    "waypoints-relaxed": waypoints_relaxed,
    "climb-payload": climb_payload,
    "hover-wind": hover_wind,
    "hover-wind-80hz": hover_wind_80hz,
    "waypoints-noisy": waypoints_noisy,
    "hexa-rotor-out": hexa_rotor_out,
    "hexa-rotor-out-80hz": hexa_rotor_out_80hz,
    "figure8": figure8,
    "circle": circle,
    "helix": helix,
}

# Left out of ``--scenarios all`` (compare, sweep): flown at 80 Hz, they run at 0.3 to 2 times
# real time on two CPU cores, where the others run at 20 to 50. Named, they fly like any other.
NOT_IN_ALL = ("hover-wind-80hz", "hexa-rotor-out-80hz")


def default_config(name: str) -> RunConfig:
    if name not in SCENARIOS:
        raise UserError(f"unknown scenario {name!r}; choose from: {', '.join(SCENARIOS)}")
    return SCENARIOS[name]().validated()
