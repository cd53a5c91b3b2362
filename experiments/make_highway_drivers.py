#!/usr/bin/env python3
"""highway-env's drivers as torchstack driver types (SPEC 15 (b), issue 27).

``python experiments/make_highway_drivers.py`` writes

* ``configs/highway_drivers/*.npy``: the stage utility g^F(x, a, b) ``[S, 6, 6]`` of each highway-env
  driver on the paper's road (:func:`torchstack.drive.envs.highway_drivers.highway_utility`: IDM's
  acceleration and MOBIL's lane-change incentive of highway-env's own vehicle models);
* ``configs/highway_drivers.toml``: the paper's road under the swept lane-change rule (the rule the
  assistant plans with in highway-env) with five of them as its driver types.

Every command then takes them as drivers given by their own utility (SPEC 11): trees, meta-learning,
adaptation, and ``evaluate.py --sim highway``. Needs the optional extra ``pip install -e '.[highway]'``.

``--task merge`` writes the same five drivers on merge-v0's road instead (``configs/merge.toml``'s road, cars and
resets, issue 43 item 5): ``configs/merge_drivers/*.npy`` (float32) and ``configs/merge_drivers.toml``. Their desired
speeds scale with the road's top speed (30 m/s there: three times the paper road's), and none of them knows the
ramp ends: IDM brakes for its obstacle as for a car ahead, MOBIL changes lanes where it gains.
"""
import argparse
import os
import re
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from driver_types import write_driver_types  # noqa: E402  (the .npy files and the config)

from torchstack.config import load_config  # noqa: E402
from torchstack.drive.envs.highway_drivers import highway_utility  # noqa: E402

DRIVERS = (
    ("idm", "highway-env IDM/MOBIL, defaults (desired 10 m/s)", (0, 0, 0)),
    ("idm-fast", "highway-env IDM/MOBIL, desired speed 15 m/s", (0, 1, 0)),
    ("idm-slow", "highway-env IDM/MOBIL, desired speed 5 m/s", (0, 0, 0)),
    ("aggressive", "highway-env AggressiveVehicle (linear model, MOBIL threshold 1 m/s^2)", (0, 1, 0)),
    ("defensive", "highway-env DefensiveVehicle (linear model, MOBIL threshold 1 m/s^2)", (0, 1, 0)),
)
HEADER = """# highway-env's drivers (issue 27, SPEC 15 (b); docs/highway.md), written by
#   python experiments/make_highway_drivers.py
# The paper's road under the swept lane-change rule (the rule the assistant plans with in highway-env);
# each driver's stage utility g^F(x, a, b) [S, 6, 6] (the file named by `utility`) comes from highway-env's
# own behaviour models: IDM's acceleration in her lane and MOBIL's lane-change incentive.
lane_change = "swept"
type_probs = [0.2, 0.2, 0.2, 0.2, 0.2]
"""


TASK_HEADER = """# highway-env's drivers on merge-v0's road (issue 43 item 5; docs/highway.md), written by
#   python experiments/make_highway_drivers.py --task merge
# configs/merge.toml's road, cars and resets (highway.task = "merge"); each driver's stage utility g^F(x, a, b)
# [S, 6, 6] (the file named by `utility`, float32) comes from highway-env's own behaviour models, their desired
# speeds three times the paper road's (the top speed is 30 m/s): IDM's acceleration in her lane (its obstacle at the
# ramp's end is a car ahead to brake for) and MOBIL's lane-change incentive. None of them knows the ramp ends.
type_probs = [0.2, 0.2, 0.2, 0.2, 0.2]
"""


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", choices=("merge",), help="the drivers on this highway-env task's road instead")
    args = p.parse_args(argv)
    if args.task is None:
        config = load_config(None, ["lane_change=swept"])
        write_driver_types(ROOT, "highway_drivers", HEADER, DRIVERS, lambda kind: highway_utility(config, kind))
        return
    path = os.path.join(ROOT, "configs", f"{args.task}.toml")
    config = load_config(path)
    with open(path) as f:  # the task's road keys and tables, without its comment and its driver types
        road = f.read().split("[[driver_types]]")[0]
    road = "\n".join(line for line in road.splitlines() if not line.startswith("#")).strip() + "\n"
    start = list(config.scenario.driver_types[0].start)
    scale = (config.scenario.velocities - 1) * config.highway.cell_m / 10.0  # the desired speeds (highway_drivers)
    drivers = [(kind, re.sub(r"(\d+) m/s(?!\^)", lambda m: f"{int(m.group(1)) * scale:g} m/s", name), start)
               for kind, name, _ in DRIVERS]
    write_driver_types(ROOT, f"{args.task}_drivers", TASK_HEADER + road, drivers,
                       lambda kind: highway_utility(config, kind), dtype="float32")


if __name__ == "__main__":
    main()
