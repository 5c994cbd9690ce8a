"""What a multirotor can still do at hover with one rotor dead: each rotor's range over every
command that hovers, and the torque about each axis it can still make, by linear programming.

    python scripts/rotor_out_authority.py [--model models/hexarotor.xml] [--rotor 0]

At hover the commands u (nu,) within their ranges must give the hover wrench that the intact
trim gives, A u = A u_trim (``Vehicle.allocation``'s thrust and torque rows: the weight as
thrust and zero torque about the COM), with the dead rotor's u_i = 0. For each other rotor the script prints its least and greatest command over
that set; for each torque axis the interval reachable at full weight with the other two
torques zero, beside the intact vehicle's; and the pitch interval with the yaw torque left
free. An interval with an end at 0 is authority in one direction only.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.optimize import linprog

from empc_mj.model import DEFAULT_MODEL, PACKAGE_MODELS, analyse

AXES = {1: "roll", 2: "pitch", 3: "yaw"}


def extreme(c, A_eq, b_eq, bounds) -> float | None:
    """min c.u over {A_eq u = b_eq, bounds}, or None where no command satisfies it."""
    res = linprog(c, A_eq=A_eq, b_eq=b_eq, bounds=bounds, method="highs")
    return res.fun if res.success else None


def interval(row, A_eq, b_eq, bounds, unit: str = "") -> str:
    """'low .. high' of row.u over the set, or 'none' where the set is empty."""
    low, high = extreme(row, A_eq, b_eq, bounds), extreme(-row, A_eq, b_eq, bounds)
    if low is None or high is None:
        return "none"
    clean = [0.0 if abs(x) < 1e-9 else x for x in (low, -high)]   # the solver's round-off
    return f"{clean[0]:.4g} .. {clean[1]:.4g}{unit}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(PACKAGE_MODELS / "hexarotor.xml"),
                   help=f"MJCF file (default: the hexarotor; the quadrotor is {DEFAULT_MODEL})")
    p.add_argument("--rotor", type=int, default=0, help="the dead actuator (0-based)")
    args = p.parse_args()
    v = analyse(args.model)
    A = np.asarray(v.allocation, float)[2:]                 # thrust, tau_x, tau_y, tau_z
    hover = A @ v.trim          # the model analysis's hover wrench (its gravity, COM, offset)
    intact = list(zip(v.ctrl_lo, v.ctrl_hi))
    dead = [(0.0, 0.0) if i == args.rotor else b for i, b in enumerate(intact)]
    print(f"{v.name}: {v.nu} rotors, mass {v.mass:g} kg, rotor {args.rotor} dead")
    if extreme(np.zeros(v.nu), A, hover, dead) is None:
        print("  no command hovers: the other rotors cannot give the weight with zero torque")
    for i in range(v.nu):
        if i != args.rotor:
            span = interval(np.eye(v.nu)[i], A, hover, dead, " N")
            print(f"  rotor {i} over the hovering commands: {span}")
    for ax, name in AXES.items():
        others = [0, *(a for a in AXES if a != ax)]
        print(f"  {name} torque at full weight, the other two zero: "
              f"{interval(A[ax], A[others], hover[others], dead, ' N m')} "
              f"(intact {interval(A[ax], A[others], hover[others], intact)})")
    print(f"  pitch torque with the yaw torque free: "
          f"{interval(A[2], A[[0, 1]], hover[[0, 1]], dead, ' N m')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
