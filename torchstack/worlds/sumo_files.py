"""The files a scenario makes in Eclipse SUMO (SPEC 21): its road network and each drive's vehicles, for
:class:`~torchstack.worlds.sumo.SumoWorld` (which imports this module once SUMO is known to be installed).

**The road** (:func:`write_network`, once a world, into a temporary folder that goes with it, never the user's
tree): a straight edge of ``lanes`` lanes (SUMO's 3.2 m; SUMO's lane 0 is the rightmost, game lane 0) written as
plain XML nodes and edges and built by ``netconvert``; ``positions`` cells of ``sumo.cell_m`` metres from its start,
and beyond the last cell as much road as the drive can cover, so that the ego never runs out of it. Each drive's
vehicles (:func:`write_routes`, at every reset): the scenario's obstacles as vehicles standing at their cells'
centres on a ``<stop parking="false">`` (a stop, not setSpeed(0), so that SUMO's traffic sees a standing car:
SUMO issue 13086); its traffic as vehicles at their cells and speeds, each driving at its constant speed in its lane
(speedMode 0 and setSpeed; laneChangeMode 0: no lane change); the ego at her start; each goal cell as a point of
interest. Every car is ``sumo.vehicle_length`` long with no minimum gap: SUMO's collisions (``collision.action``
warn, ``collision.mingap-factor`` 0) are physical contact only.

**SUMO's own traffic** (``sumo.traffic = "flows"``): instead of the scenario's cars, a flow of ``sumo.flow_per_hour``
cars an hour entering at the road's start in random lanes, each of a vType drawn per car (Krauss or IDM
car-following, ``sumo.krauss_share`` of them Krauss, LC2013 lane changing, a speed factor of deviation
``sumo.speed_dev``), driving for ``sumo.warmup`` seconds before her car enters (the cars within ``sumo.clear_cells``
of her start in her lane are taken off the road then: :class:`~torchstack.worlds.sumo.SumoWorld`).
"""
from __future__ import annotations

import os
import subprocess

import sumolib

from ..config import Config

LANE_WIDTH = 3.2
"""SUMO's default lane width in metres."""
EDGE = "road"
EGO = "ego"
OBSTACLE = "obstacle"
CAR = "car"
FLOW = "flow"


def write_network(folder: str, config: Config, cells: int) -> str:
    """The road of ``config`` (module docstring), ``cells`` cells long, written into ``folder`` with netconvert;
    returns the path of the network file."""
    sc, sumo = config.scenario, config.sumo
    length = cells * sumo.cell_m
    speed = max(sc.velocities - 1, 1) * sumo.cell_m
    nodes, edges, net = (os.path.join(folder, f"road.{ext}.xml") for ext in ("nod", "edg", "net"))
    with open(nodes, "w") as f:
        f.write(f'<nodes>\n    <node id="start" x="0.00" y="0.00"/>\n    <node id="end" x="{length:.2f}" y="0.00"/>\n'
                '</nodes>\n')
    with open(edges, "w") as f:
        f.write(f'<edges>\n    <edge id="{EDGE}" from="start" to="end" numLanes="{sc.lanes}" speed="{speed:.2f}" '
                f'width="{LANE_WIDTH:.2f}"/>\n</edges>\n')
    done = subprocess.run([sumolib.checkBinary("netconvert"), "--node-files", nodes, "--edge-files", edges,
                           "--output-file", net, "--no-turnarounds", "true", "--no-warnings", "true"],
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"netconvert failed on the road of the scenario: {done.stderr.strip()[-400:]}")
    return net


def ego_depart(config: Config) -> float:
    """When her car enters SUMO: at once, or after ``sumo.warmup`` seconds of SUMO's own traffic."""
    return config.sumo.warmup if config.sumo.traffic == "flows" else 0.0


def write_routes(path: str, config: Config, start: tuple, autopilot: bool = False) -> None:
    """This drive's vehicles (module docstring): the obstacles, the traffic, the ego at ``start`` [p, y, v] (driven by
    the bridge, or with ``autopilot`` by SUMO's own models: ``sumo.own_model`` and LC2013 with SUMO's default
    parameters but its imperfection ``sumo.own_sigma`` and speed factor ``sumo.own_speed_factor``), and the
    goal's point of interest, into the route file ``path``."""
    sc, sumo = config.scenario, config.sumo
    c, length = sumo.cell_m, sumo.vehicle_length
    top = max(sc.velocities - 1, 1) * c

    def front(p: int) -> float:  # SUMO places a car by its front; the game by its cell, the centre here
        return (p + 0.5) * c + length / 2

    car = (f'length="{length:.2f}" minGap="0" maxSpeed="{2 * top:.2f}" accel="100" decel="100" '
           'emergencyDecel="100" sigma="0" speedFactor="1" speedDev="0"')
    own = (f'length="{length:.2f}" carFollowModel="{sumo.own_model}" laneChangeModel="LC2013" '
           f'sigma="{sumo.own_sigma:g}" speedFactor="{sumo.own_speed_factor:g}" speedDev="0"')  # SUMO's own driver
    lines = ['<routes>',
             f'    <vType id="{EGO}" {own if autopilot else car} color="0,120,255"/>',
             f'    <vType id="{CAR}" {car} color="220,40,40"/>',
             f'    <vType id="{OBSTACLE}" {car} color="60,60,60"/>',
             f'    <route id="{EDGE}" edges="{EDGE}"/>']
    for i, (p, y) in enumerate(sc.obstacles):
        lines += [f'    <vehicle id="{OBSTACLE}{i}" type="{OBSTACLE}" route="{EDGE}" depart="0" departLane="{y}" '
                  f'departPos="{front(p):.2f}" departSpeed="0" insertionChecks="none">',
                  f'        <stop lane="{EDGE}_{y}" endPos="{front(p):.2f}" duration="1000000" parking="false"/>',
                  '    </vehicle>']
    for i, (p, y, v) in enumerate(sc.traffic):
        lines.append(f'    <vehicle id="{CAR}{i}" type="{CAR}" route="{EDGE}" depart="0" departLane="{y}" '
                     f'departPos="{front(p):.2f}" departSpeed="{v * c:.2f}" insertionChecks="none"/>')
    if sumo.traffic == "flows":  # SUMO's own cars: Krauss or IDM drawn per car, LC2013, a speed factor each
        shares = (("krauss", "Krauss", sumo.krauss_share), ("idm", "IDM", 1 - sumo.krauss_share))
        lines += ['    <vTypeDistribution id="flow">']
        lines += [f'        <vType id="flow_{name}" carFollowModel="{model}" laneChangeModel="LC2013" '
                  f'length="{length:.2f}" speedDev="{sumo.speed_dev:g}" probability="{share:g}" color="220,40,40"/>'
                  for name, model, share in shares if share > 0]
        lines += ['    </vTypeDistribution>',
                  f'    <flow id="{FLOW}" type="flow" route="{EDGE}" begin="0" end="1000000" '
                  f'vehsPerHour="{sumo.flow_per_hour:g}" departLane="random" departSpeed="desired" departPos="base"/>']
    p, y, v = start
    depart = min(v * c, sumo.own_speed_factor * top) if autopilot else v * c  # SUMO's driver: no faster than it may
    lines += [f'    <vehicle id="{EGO}" type="{EGO}" route="{EDGE}" depart="{ego_depart(config):g}" departLane="{y}" '
              f'departPos="{front(p):.2f}" departSpeed="{depart:.2f}" insertionChecks="none"/>', '</routes>', '']
    with open(path, "w") as f:
        f.write("\n".join(lines))
    pois = [f'    <poi id="goal{i}" lane="{EDGE}_{gy}" pos="{(gp + 0.5) * c:.2f}" color="255,200,0"/>'
            for i, (gp, gy) in enumerate(sc.goal_cells())]
    with open(os.path.join(os.path.dirname(path), "goal.add.xml"), "w") as f:
        f.write("\n".join(["<additional>", *pois, "</additional>", ""]))
