#!/usr/bin/env python3
"""Why the paper's road is hard under the swept lane-change rule (SPEC 15, issue 27; docs/highway.md): on the
game's own grid, the oracle (her true utility as the planner's model, Alg. 4) drives every type from every free
start at speed 0, under SPEC 2's lane changes and under ``lane_change = "swept"``, and for each the start states
from which no action sequence reaches the goal (breadth-first over the dynamics) and those from which the
oracle's drive does not. Prints one line per rule and type. Not run in CI.

    python experiments/swept_grid_oracle.py [--config configs/traffic.toml] [--steps 15]
"""
import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", help="scenario config (default: the paper's road with the package's defaults)")
    p.add_argument("--steps", type=int, help="step limit (default: the plan's)")
    args = p.parse_args(argv)
    from torchstack.config import load_config, step_limit
    from torchstack.drive.planning.choice import closed_loop
    from torchstack.drive.planning.plans import make_plan
    from torchstack.game.horizon import steps_to_goal
    from torchstack.game.scenario import build_tables, state_index, state_of
    cfg = load_config(args.config)
    steps = args.steps or step_limit(cfg.plan, cfg.scenario)
    for rule in ("paper", "swept"):
        sc = dataclasses.replace(cfg.scenario, lane_change=rule, traffic=())
        t = build_tables(sc)
        taken = {tuple(o) for o in sc.obstacles} | set(sc.goal_cells())
        starts = [state_index(sc, (q, y, 0)) for q in range(sc.positions) for y in range(sc.lanes) if (q, y) not in taken]
        n = steps_to_goal(t.next_state, t.goal_mask)
        never = [list(state_of(sc, s)) for s in starts if n[s] < 0]
        for k in range(sc.num_types):
            plan = make_plan(t, t.driver_reward[k], k, terminal=cfg.plan.terminal_value,
                             terminal_stages=cfg.plan.terminal_stages)
            _, reached = closed_loop(t, plan.leader_policy, plan.driver_response, t.driver_reward[k], steps)
            failed = [list(state_of(sc, s)) for s in starts if not reached[s]]
            print(f"{rule:>5}  type {k + 1}: the oracle reaches the goal from {len(starts) - len(failed)} of {len(starts)} "
                  f"starts; unreachable by any actions: {len(never)}; failed: {failed}")


if __name__ == "__main__":
    main()
