#!/usr/bin/env python3
"""SUMO's own drivers as torchstack driver types (SPEC 21, issue 44 item 4).

``python experiments/make_sumo_drivers.py`` writes

* ``configs/sumo_drivers/*.npy``: the stage utility g^F(x, a, b) ``[S, 6, 6]`` of each SUMO driver on the paper's
  road (:func:`torchstack.worlds.sumo_drivers.sumo_utility`: the lane and speed SUMO's own car-following model and
  LC2013 take in one game step from each state);
* ``configs/sumo_drivers.toml``: the paper's road under the ``swept_own`` lane-change rule (the rule the assistant
  plans with in SUMO) with five of them as its driver types.

Every command then takes them as drivers given by their own utility (SPEC 11): trees, meta-learning, adaptation, and
``evaluate.py --sim sumo``. Needs the optional extra ``pip install -e '.[sumo]'``.
"""
import os
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from driver_types import write_driver_types  # noqa: E402  (the .npy files and the config)

from torchstack.config import load_config  # noqa: E402
from torchstack.worlds.sumo_drivers import sumo_utility  # noqa: E402

DRIVERS = (  # file name, type name, SUMO's car-following model, speed factor, start
    ("krauss", "SUMO Krauss/LC2013, defaults (10 m/s on this road)", "Krauss", 1.0, (0, 0, 0)),
    ("krauss-fast", "SUMO Krauss/LC2013, speed factor 1.5", "Krauss", 1.5, (0, 1, 0)),
    ("krauss-slow", "SUMO Krauss/LC2013, speed factor 0.5", "Krauss", 0.5, (0, 0, 0)),
    ("idm", "SUMO IDM/LC2013, defaults", "IDM", 1.0, (0, 1, 0)),
    ("idm-slow", "SUMO IDM/LC2013, speed factor 0.5", "IDM", 0.5, (0, 1, 0)),
)
HEADER = """# SUMO's own drivers (issue 44, SPEC 21; docs/sumo.md), written by
#   python experiments/make_sumo_drivers.py
# The paper's road under the swept_own lane-change rule (the rule the assistant plans with in SUMO); each
# driver's stage utility g^F(x, a, b) [S, 6, 6] (the file named by `utility`) comes from SUMO's own models: the
# lane and speed its car-following model (Krauss or IDM) and LC2013 take in one game step from each state.
lane_change = "swept_own"
type_probs = [0.2, 0.2, 0.2, 0.2, 0.2]
"""


def main():
    def utility(kind):
        _, model, factor, _ = next(d[1:] for d in DRIVERS if d[0] == kind)
        return sumo_utility(load_config(None, ["lane_change=swept_own", f"sumo.own_model={model}",
                                               f"sumo.own_speed_factor={factor}"]))
    write_driver_types(ROOT, "sumo_drivers", HEADER, [(k, n, start) for k, n, _, _, start in DRIVERS], utility)


if __name__ == "__main__":
    main()
