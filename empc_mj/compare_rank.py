"""The comparison's rank summary: per scenario, the controllers ordered by what the scenario
asks of them; over the scenarios, each controller's mean rank and its first places.

Within a scenario a controller is judged, in turn, by

1. its success rate: the fraction of its runs that end ``ok`` and held (within
   ``compare.NEAR_M`` of the goal in force), higher first;
2. where any of its runs succeeded, the scenario's own measure over the runs that have one
   (cells without a success share their rank: how far a lost vehicle flew says nothing):
   the settle time for one goal
   (``single``; a controller none of whose runs settles is behind every one that does), the
   waypoints reached for a waypoint list (``multi``, more first), the tracking RMS for a
   moving reference (``track``);
3. then the RMS position error over the last 20 s (``single``: how closely it holds, also
   where it never settles), the cross-track RMS (``multi``) or the tracking max (``track``).

Equal keys share the better rank (1, 1, 3). A missing or non-finite mean counts as the worst.
A first place counts where the controller also succeeded.
"""

from __future__ import annotations

import math

MEASURES = {   # kind -> ((key, sign): sign +1 smaller is better, -1 larger is better), in turn
    "single": (("settle_time_s", 1), ("rms_pos_err_m", 1)),
    "multi": (("waypoints_reached", -1), ("cross_track_rms_m", 1)),
    "track": (("tracking_rms_m", 1), ("tracking_max_m", 1)),
}


def success_rate(row: dict) -> float:
    """Runs that end ok and held, as a fraction of the cell's runs."""
    return row["success"] / row["runs"] if row["runs"] else 0.0


def _value(row: dict, key: str, sign: int) -> float:
    mean = row[key]["mean"]
    return sign * mean if mean is not None and math.isfinite(mean) else math.inf


def rank_key(row: dict, kind: str) -> tuple:
    """The tuple that orders controllers within a scenario of ``kind`` (smaller is better)."""
    rate = success_rate(row)
    return (-rate,) + tuple(_value(row, k, s) if rate > 0 else math.inf
                            for k, s in MEASURES[kind])


def ranks(results: dict) -> dict:
    """{"per_scenario": {scenario: {controller: rank}}, "mean": {controller: mean rank},
    "firsts": {controller: scenarios ranked 1}, "scenarios": {controller: scenarios ranked}}
    from ``compare.assemble``'s results."""
    per, firsts = {}, {}
    for scen, block in results["summary"].items():
        kind = results["scenarios"][scen]["kind"]
        keys = {ctrl: rank_key(row, kind) for ctrl, row in block.items()}
        per[scen] = {ctrl: 1 + sum(other < key for other in keys.values())
                     for ctrl, key in keys.items()}
        for ctrl, rank in per[scen].items():
            firsts[ctrl] = firsts.get(ctrl, 0) + (rank == 1 and success_rate(block[ctrl]) > 0)
    controllers = list(dict.fromkeys(c for block in per.values() for c in block))
    mean = {c: sum(p[c] for p in per.values() if c in p) / sum(c in p for p in per.values())
            for c in controllers}
    return {"per_scenario": per, "mean": mean,
            "firsts": {c: firsts[c] for c in controllers},
            "scenarios": {c: sum(c in p for p in per.values()) for c in controllers}}


def ranks_markdown(results: dict) -> list[str]:
    """The rank table: a row per controller (best mean rank first), a column per scenario."""
    r = ranks(results)
    scens = list(r["per_scenario"])
    order = sorted(r["mean"], key=lambda c: (r["mean"][c], c))
    lines = ["## Ranks", "",
             "Per scenario: success rate (runs ok and held), then the scenario's measure "
             "(settle time; waypoints reached; tracking RMS), then the RMS error over the "
             "last 20 s, cross-track RMS or tracking max; ties share the better rank, and "
             "controllers none of whose runs succeeded share theirs. First places: where the "
             "controller also succeeded.", "",
             "| controller | mean rank | first places | " + " | ".join(scens) + " |",
             "|---" * (3 + len(scens)) + "|"]
    for c in order:
        cells = [str(r["per_scenario"][s].get(c, "—")) for s in scens]
        lines.append(f"| {c} | {r['mean'][c]:.2f} | {r['firsts'][c]}/{r['scenarios'][c]} | "
                     + " | ".join(cells) + " |")
    lines.append("")
    return lines
