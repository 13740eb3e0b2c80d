"""Write hull_recorded.csv: the hull rates of a terrain run, for the ``recorded`` hull example.

    python scenarios/data/make_hull_recorded.py

It runs the shipped two-axis vehicle on an ISO 8608 class D road at 8 m/s for 12 s (road seed 3,
passive turret and gun) and writes time, yaw_rate, pitch_rate, roll_rate and bounce_velocity every
10 ms (1,200 rows, 0 to 11.99 s).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from turret_stab import run
from turret_stab.scenario import scenario_from_text

SCENARIO = """
name = "make-hull-recorded"
duration = 12.0
[sim]
model = "turret_two_axis"
[hull]
kind = "terrain"
road_class = "D"
speed = 8.0
road_seed = 3
yaw_amplitude = [0.05]
yaw_frequency = [0.1]
"""


def main() -> None:
    trace = run(scenario_from_text(SCENARIO, "make_hull_recorded")).trace
    every = 100  # 10 ms at the 1e-4 s control period
    rows = slice(0, None, every)
    v = trace.vehicle
    table = np.column_stack([
        trace.time[rows], trace.axes["azimuth"].hull_rate[rows], v["hull_pitch_rate"][rows],
        v["hull_roll_rate"][rows], v["hull_bounce_velocity"][rows],
    ])  # fmt: skip
    path = Path(__file__).with_name("hull_recorded.csv")
    header = "time,yaw_rate,pitch_rate,roll_rate,bounce_velocity"
    note = "# hull rates of a terrain run (class D, 8 m/s, road seed 3): see make_hull_recorded.py"
    np.savetxt(path, table, delimiter=",", header=f"{note}\n{header}", comments="", fmt="%.9g")
    print(f"wrote {path} ({len(table)} rows)")


if __name__ == "__main__":
    main()
