#!/usr/bin/env python3
"""Which cells a lane change sweeps in highway-env, from standstill and moving (SPEC 15 and 19, issue 42 item 6;
docs/highway.md, "A lane-change rule that matches the physics").

The ego at [p, y] of a 14-position, 3-lane road (p = 4..7, every lane), either standing (v = 0 from the start),
just stopped (at [p, y, v] with v = 2 or 1, one stop step, then [p, y, 0]: highway-env's car stops a little
ahead of its cell's centre), or moving (v = 1, 2). Then every pair (a, b) that SPEC 2 combines into a lane change
with v' >= 1 (both orders of who does what), with ONE obstacle (highway-env's ``Obstacle``, 2 m) at each cell
around the manoeuvre: its own lane at p+1..p+3, the target lane at p-1..p+3, a crossed lane (a change of two lanes)
at p-1..p+3; and the same with a parked car (a traffic vehicle with v = 0, 4 m, SPEC 14) there instead.
Recorded: whether highway-env crashes in that step, and whether the game predicts it under the rule in the code
(``lane_change = "swept"``: for an obstacle the next state is the obstacle's cell, for a car ``collisions``).

Prints one table per start and move class (crashes in highway-env / predicted by the game / missed by the game,
per cell), then every miss. Not run in CI (about two minutes on one core).

    python experiments/swept_standstill.py [--positions 4 5 6 7]
"""
import argparse
import dataclasses
import os
import sys
from collections import defaultdict

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

DV, DY = (0, 1, -1, 0, 0, 0), (0, 0, 0, 1, -1, 0)
NAMES = ("keep", "acc", "dec", "left", "right", "stop")
STARTS = {  # name: (the start's v, the steps before the manoeuvre)
    "standing (v = 0)": (0, ()),
    "stopped from v = 2": (2, ((5, 0),)),
    "stopped from v = 1": (1, ((5, 0),)),
    "moving at v = 1": (1, ()),
    "moving at v = 2": (2, ()),
    "slowed to v = 1 from v = 2": (2, ((2, 0),)),  # off the cell's centre, as a stopped car is
    "sped up to v = 1 from v = 0": (0, ((1, 0),)),
    "sped up to v = 2 from v = 1": (1, ((1, 0),)),
}
OWN, TARGET, CROSSED = range(1, 4), range(-1, 4), range(-1, 4)  # offsets from p


def lane_changes(sc, y, v):
    """The pairs (a, b) (no stop) that change lane with v' >= 1 from lane y at speed v, with (y', v')."""
    from torchstack.game.swept import combined_targets
    out = []
    for a in range(5):
        for b in range(5):
            y2, v2 = combined_targets(sc, y, v, a, b)
            if y2 != y and v2 >= 1:
                out.append((a, b, y2, v2))
    return out


def cells(sc, p, y, y2):
    """``[(label, (q, lane))]``: the cells around a lane change from [p, y] to lane y2 (on the road)."""
    s = 1 if y2 > y else -1
    out = [(f"own p+{d}", (p + d, y)) for d in OWN]
    out += [(f"target p{d:+d}" if d else "target p", (p + d, y2)) for d in TARGET]
    if abs(y2 - y) == 2:
        out += [(f"crossed p{d:+d}" if d else "crossed p", (p + d, y + s)) for d in CROSSED]
    return [(label, c) for label, c in out if 0 <= c[0] < sc.positions]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--positions", type=int, nargs="+", default=[4, 5, 6, 7], help="the ego's p (default 4..7)")
    ap.add_argument("--starts", nargs="+", choices=list(STARTS), default=list(STARTS))
    args = ap.parse_args(argv)
    import gymnasium

    import torchstack.drive.envs  # noqa: F401  (registers the ids)
    from torchstack.config import load_config
    from torchstack.drive.envs import HIGHWAY_ID
    from torchstack.game.scenario import build_tables, state_index, state_of
    from torchstack.game.traffic import collisions

    base = load_config(None, ["positions=14", "obstacles=[]", "goal=[13,0,0]"])
    game = dataclasses.replace(base.scenario, lane_change="swept")
    tables, hits = {}, {}

    def obstacle_game(cell):
        if cell not in tables:
            tables[cell] = build_tables(dataclasses.replace(game, obstacles=(cell,) if cell else ())).next_state
        return tables[cell]

    def vehicle_game(cell, k):
        if (cell, k) not in hits:
            hits[cell, k] = collisions(dataclasses.replace(game, traffic=((*cell, 0),)), k)
        return hits[cell, k]

    def after(x, pre):  # the game's state after the steps before the manoeuvre, on an empty road
        for a, b in pre:
            x = int(obstacle_game(None)[x, a, b])
        return x

    def drive(start, steps, obstacle=None, car=None):
        sc = dataclasses.replace(base.scenario, obstacles=(obstacle,) if obstacle else (),
                                 traffic=((*car, 0),) if car else ())
        env = gymnasium.make(HIGHWAY_ID, config=dataclasses.replace(base, scenario=sc), start=start, max_steps=10)
        env.reset(seed=0)
        info = {"state": start}
        for i, action in enumerate(steps):
            _, _, _, _, info = env.step(action)
            if info["crashed"]:
                return i, info["state"]
        return None, info["state"]

    table = defaultdict(lambda: defaultdict(lambda: [0, 0, 0, 0]))  # (start, move) -> cell -> [n, hw, game, missed]
    misses, alarms, odd = [], [], []
    for name in args.starts:
        v0, pre = STARTS[name]
        for p in args.positions:
            for y in range(game.lanes):
                p0 = p - (state_of(game, after(state_index(game, (p, y, v0)), pre))[0] - p)  # the pre steps end at p
                x = after(state_index(game, (p0, y, v0)), pre)  # the manoeuvre's state [p, y, v]
                _, _, v = state_of(game, x)
                for a, b, y2, v2 in lane_changes(game, y, v):
                    move = f"v {v} -> {v2}, {abs(y2 - y)} lane{'s' if abs(y2 - y) > 1 else ''}"
                    steps = (*pre, (a, b))
                    crashed, at = drive((p0, y, v0), steps[:-1])
                    if crashed is not None or tuple(at) != (p, y, v):
                        odd.append((name, p, y, a, b, f"before the move: crashed {crashed}, at {at} (the game's "
                                                      f"{[p, y, v]})"))
                    crashed, _ = drive((p0, y, v0), steps)
                    if crashed is not None:
                        odd.append((name, p, y, a, b, "crashes on an empty road"))
                    for label, cell in cells(game, p, y, y2):
                        for what in ("obstacle", "parked car"):
                            if what == "obstacle":
                                crashed, got = drive((p0, y, v0), steps, obstacle=cell)
                                nxt = state_of(game, int(obstacle_game(cell)[x, a, b]))
                                predicted = nxt[:2] == cell
                            else:
                                crashed, got = drive((p0, y, v0), steps, car=cell)
                                predicted = bool(vehicle_game(cell, len(pre))[x, a, b])
                                nxt = None
                            if crashed is not None and crashed < len(pre):
                                odd.append((name, p, y, a, b, f"crashes into the {what} at {cell} before the move"))
                                continue
                            hw = crashed is not None
                            row = table[name, move, what][label]
                            row[0] += 1
                            row[1] += hw
                            row[2] += predicted
                            row[3] += hw and not predicted
                            if hw and not predicted:
                                misses.append((name, what, [p, y, v], NAMES[a], NAMES[b], cell, nxt))
                            elif predicted and not hw:
                                alarms.append((name, what, [p, y, v], NAMES[a], NAMES[b], cell, nxt, got))

    print("Cells around a lane change with v' >= 1, one obstacle (2 m) or parked car (4 m) at a time; p in "
          f"{args.positions}, every lane; per cell: highway-env crashes / the game (swept rule) predicts / missed "
          "by the game, of n drives.\n")
    for (name, move, what), row in table.items():
        print(f"{name}, {move}, {what}:")
        for label, (n, hw, g, m) in row.items():
            print(f"  {label:>12}  crashes {hw:>3} / predicted {g:>3} / missed {m:>3}  of {n:>3}")
    print(f"\n{len(misses)} missed by the game (highway-env crashes, the game drives on):")
    for m in misses:
        print("  ", *m)
    print(f"\n{len(alarms)} predicted by the game where highway-env does not crash (conservative):")
    for m in alarms[:40]:
        print("  ", *m)
    if len(alarms) > 40:
        print(f"   ... and {len(alarms) - 40} more")
    for o in odd:
        print("  note:", *o)


if __name__ == "__main__":
    main()
