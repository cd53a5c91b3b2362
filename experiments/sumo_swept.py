#!/usr/bin/env python3
"""Which cells a lane change sweeps in SUMO (SPEC 21; docs/sumo.md, "Where SUMO and the game differ"), as
``experiments/swept_standstill.py`` measures it in highway-env.

The ego at [p, y] of a 14-position, 3-lane road (p = 4..6, every lane), standing (v = 0), just stopped (one stop
step from v = 2: in SUMO a stop is instant, so it stands at its cell's centre) or moving (v = 1, 2); then every pair
(a, b) that SPEC 2 combines into a lane change with v' >= 1, with ONE obstacle (a SUMO vehicle on a stop) or one
parked car (a traffic vehicle with v = 0) at each cell around the manoeuvre: its own lane at p+1..p+3, the target
lane at p-1..p+3, a crossed lane (a change of two lanes) at p-1..p+3. Recorded: whether SUMO crashes in that step
(``getCollisions``), whether it refused the change (no gap), and whether the game predicts a crash under
``lane_change = "swept"`` (for an obstacle the next state is the obstacle's cell, for a car ``collisions``).

Prints one table per start and move (SUMO crashes / refuses / the game predicts / the game misses, per cell),
then every miss. About two minutes on one core.

    python experiments/sumo_swept.py [--positions 4 5 6] [--set sumo.lane_change_duration=1]
"""
import argparse
import dataclasses
import os
import sys
from collections import defaultdict

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from swept_standstill import cells, lane_changes  # noqa: E402  (the same lane changes and cells as in highway-env)

NAMES = ("keep", "acc", "dec", "left", "right", "stop")
STARTS = {"standing (v = 0)": (0, ()), "stopped from v = 2": (2, ((5, 0),)), "moving at v = 1": (1, ()),
          "moving at v = 2": (2, ())}
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--positions", type=int, nargs="+", default=[4, 5, 6])
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config overrides (sumo.*)")
    args = ap.parse_args(argv)
    import torch
    torch.set_default_dtype(torch.float64)
    from torchstack.config import load_config
    from torchstack.game.scenario import build_tables, state_index, state_of
    from torchstack.game.traffic import collisions
    from torchstack.worlds.sumo import SumoWorld

    base = load_config(None, ["positions=14", "obstacles=[]", "goal=[13,0,0]", *args.set])
    game = dataclasses.replace(base.scenario, lane_change=base.sumo.lane_change)
    empty = build_tables(game).next_state
    worlds, tables, hits = {}, {}, {}

    def world(obstacle=None, car=None):
        key = (obstacle, car)
        if key not in worlds:
            sc = dataclasses.replace(base.scenario, obstacles=(obstacle,) if obstacle else (),
                                     traffic=((*car, 0),) if car else ())
            worlds[key] = SumoWorld(dataclasses.replace(base, scenario=sc))
        return worlds[key]

    def drive(start, steps, **where):
        w = world(**where)
        w.reset(state_index(game, start), limit=10)
        out = None
        for i, (a, b) in enumerate(steps):
            out = w.step(a, b)
            if out.crashed:
                return i, out
        return None, out

    table = defaultdict(lambda: defaultdict(lambda: [0, 0, 0, 0, 0]))  # -> cell -> [n, crash, refused, game, missed]
    misses = []
    for name, (v0, pre) in STARTS.items():
        for p in args.positions:
            for y in range(game.lanes):
                x = state_index(game, (p, y, v0))
                for a, b in pre:
                    x = int(empty[x, a, b])
                _, _, v = state_of(game, x)
                for a, b, y2, v2 in lane_changes(game, y, v):
                    move = f"v {v} -> {v2}, {abs(y2 - y)} lane{'s' if abs(y2 - y) > 1 else ''}"
                    steps = (*pre, (a, b))
                    for label, cell in cells(game, p, y, y2):
                        for what in ("obstacle", "parked car"):
                            if what == "obstacle":
                                if cell not in tables:
                                    tables[cell] = build_tables(dataclasses.replace(game, obstacles=(cell,))).next_state
                                crashed, out = drive((p, y, v0), steps, obstacle=cell)
                                predicted = state_of(game, int(tables[cell][x, a, b]))[:2] == cell
                            else:
                                if (cell, len(pre)) not in hits:
                                    hits[cell, len(pre)] = collisions(dataclasses.replace(game, traffic=((*cell, 0),)),
                                                                      len(pre))
                                crashed, out = drive((p, y, v0), steps, car=cell)
                                predicted = bool(hits[cell, len(pre)][x, a, b])
                            if crashed is not None and crashed < len(pre):
                                continue
                            hit = crashed is not None
                            row = table[name, move, what][label]
                            row[0] += 1
                            row[1] += hit
                            row[2] += bool(out.refused)
                            row[3] += predicted
                            row[4] += hit and not predicted
                            if hit and not predicted:
                                misses.append((name, what, list(state_of(game, x)), NAMES[a], NAMES[b], cell))
    for w in worlds.values():
        w.close()
    print(f"Cells around a lane change with v' >= 1 in SUMO ({base.sumo.lane_change_duration:g} s a change, "
          f"{base.sumo.vehicle_length:g} m cars), one obstacle or parked car at a time; p in {args.positions}, every "
          f"lane; per cell: SUMO crashes / refuses / the game ({game.lane_change}) predicts / misses, of n drives.\n")
    for (name, move, what), row in table.items():
        print(f"{name}, {move}, {what}:")
        for label, (n, hit, refused, g, m) in row.items():
            print(f"  {label:>12}  crashes {hit:>3} / refused {refused:>3} / predicted {g:>3} / missed {m:>3}  "
                  f"of {n:>3}")
    print(f"\n{len(misses)} missed by the game (SUMO crashes, the game drives on):")
    for m in misses:
        print("  ", *m)


if __name__ == "__main__":
    main()
