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
"""
import os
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


def main():
    config = load_config(None, ["lane_change=swept"])
    write_driver_types(ROOT, "highway_drivers", HEADER, DRIVERS, lambda kind: highway_utility(config, kind))


if __name__ == "__main__":
    main()
