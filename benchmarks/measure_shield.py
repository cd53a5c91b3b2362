#!/usr/bin/env python3
"""The measurements of docs/safety.md: the keep-viable sets of the paper's road (both lane-change rules) and of
configs/traffic.toml, what the unshielded plans announce there, and the shielded DP's cost.

    OMP_NUM_THREADS=1 python benchmarks/measure_shield.py [--repeats 9]

Timings: CPU time of one process on one thread (``torch.set_num_threads(1)``), the shielded and the plain DP
in turn (the order alternating between rounds), the minimum and the median over the rounds.
"""
import argparse
import dataclasses
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import torch  # noqa: E402


def reasons(cfg, t):
    """``[S, mL]`` bool each: her keep after a drives into an obstacle (or sweeps one), off a lane, past the end."""
    from torchstack.config import KEEP
    from torchstack.game.scenario import move, obstacle_cells
    p2, y2, _ = move(cfg, t.states, raw=True)
    return dict(obstacle=obstacle_cells(cfg, t.states)[t.next_state[:, :, KEEP]],
                edge=((y2 < 0) | (y2 >= cfg.lanes))[:, :, KEEP], end=(p2 >= cfg.positions)[:, :, KEEP])


def counts(cfg, t, kv, row=0):
    """Free non-goal states; of them: outside V, A_safe != all (and why), the fallback used."""
    from torchstack.config import KEEP
    from torchstack.game.safety import crash_moves
    from torchstack.game.scenario import move, obstacle_cells
    free = kv.free[row].clone()
    free &= ~t.goal_mask
    p2, y2, _ = move(cfg, t.states, raw=True)
    edge = ((y2 < 0) | (y2 >= cfg.lanes))[:, :, KEEP]
    end = (p2 >= cfg.positions)[:, :, KEEP]
    obst = obstacle_cells(cfg, t.states)[t.next_state[:, :, KEEP]]
    restricted = free & ~kv.keep_safe[row].all(-1)
    out = dict(free=int(free.sum()), outside_V=int((free & ~kv.viable[row]).sum()), restricted=int(restricted.sum()),
               obstacle=int((free & obst.any(-1)).sum()), edge=int((free & edge.any(-1)).sum()),
               end=int((free & end.any(-1)).sum()), fallback=int((free & ~kv.keep_safe[row].any(-1)).sum()))
    if cfg.traffic:
        static = crash_moves(cfg, t.next_state, None, True)[:, :, KEEP]
        out["vehicle"] = int((free & (kv.crash[row][:, :, KEEP] & ~static).any(-1)).sum())
    return out


def timed(fns, repeats):
    """``{name: (min, median)}`` seconds of each of ``fns`` (called in turn, order alternating)."""
    times = {k: [] for k in fns}
    names = list(fns)
    for fn in fns.values():
        fn()  # warm up
    for r in range(repeats):
        for k in (names if r % 2 == 0 else names[::-1]):
            t0 = time.process_time()
            fns[k]()
            times[k].append(time.process_time() - t0)
    return {k: (min(v), sorted(v)[len(v) // 2]) for k, v in times.items()}


def paper(rule, repeats):
    from torchstack.config import ScenarioConfig
    from torchstack.game.fse import fse_dp
    from torchstack.game.safety import keep_viable
    from torchstack.game.scenario import build_tables
    cfg = dataclasses.replace(ScenarioConfig(), lane_change=rule)
    t = build_tables(cfg)
    print(f"\n## paper road, lane_change = {rule}")
    for past_end in (True, False):
        kv = keep_viable(cfg, t.next_state, past_end=past_end, arrival_goal=t.arrival_goal)
        print(f"past_end={past_end}:", counts(cfg, t, kv))
    kv = keep_viable(cfg, t.next_state, arrival_goal=t.arrival_goal)
    mask = kv.at(0)
    free = kv.free[0].clone()
    free &= ~t.goal_mask
    for k in range(t.driver_reward.shape[0]):  # the oracle plan of each type (her utility as the model)
        args = (t.next_state, t.driver_reward[k], t.driver_reward[k], t.terminal_reward, cfg.sigma, cfg.lam, cfg.gamma,
                t.arrival_goal)
        plain, shielded = fse_dp(*args), fse_dp(*args, allowed=mask)
        u = plain.leader_policy[0]
        mass = free & ((u > 1e-9) & ~mask).any(-1)
        top = free & ~mask.gather(1, u.argmax(-1, keepdim=True)).squeeze(1)
        drop = (plain.leader_value[0] - shielded.leader_value[0])[free]
        a_top = u.argmax(-1, keepdim=True)
        why = {r: int((top & m.gather(1, a_top).squeeze(1)).sum()) for r, m in reasons(cfg, t).items()}
        print(f"type {k + 1} oracle plan at t=0: {int(mass.sum())} free states with mass on a forbidden action, "
              f"{int(top.sum())} whose argmax is forbidden {why}; V^L_0 drop mean {float(drop.mean()):.3f} max "
              f"{float(drop.max()):.3f}; shielded mass off the mask {float(shielded.leader_policy[:, ~mask].abs().max())}")
    args = (t.next_state, t.leader_reward, t.driver_reward[0], t.terminal_reward, cfg.sigma, cfg.lam, cfg.gamma,
            t.arrival_goal)
    res = timed({"plain": lambda: fse_dp(*args), "shielded": lambda: fse_dp(*args, allowed=mask)}, repeats)
    print("fse_dp (leader, type 1) CPU s min/median:", {k: f"{a:.4f}/{b:.4f}" for k, (a, b) in res.items()},
          f"ratio of minima {res['shielded'][0] / res['plain'][0]:.3f}, of medians {res['shielded'][1] / res['plain'][1]:.3f}")


def traffic(repeats):
    from torchstack.config import load_config
    from torchstack.game.fse import fse_dp
    from torchstack.game.layouts import Road, driver_coefficients
    from torchstack.game.safety import keep_viable
    from torchstack.game.scenario import build_tables
    cfg = load_config(os.path.join(ROOT, "configs", "traffic.toml")).scenario
    t = build_tables(cfg)
    kv = keep_viable(cfg, t.next_state, arrival_goal=t.arrival_goal)
    print(f"\n## configs/traffic.toml (lane_change = {cfg.lane_change}), K = {kv.static_step}")
    for k in range(kv.static_step + 1):
        print(f"step {k}:", counts(cfg, t, kv, k))
    road = Road(t)
    steps = range(0, 16)
    plans = {}
    for k in steps:
        g = road.utility(t.driver_reward[0], driver_coefficients(t, 0), k)
        plans[k] = ((t.next_state, g, g, t.terminal_reward, cfg.sigma, cfg.lam, cfg.gamma, t.arrival_goal),
                    dict(alive=road.alive(k)), kv.plan(k, cfg.horizon))
    mass = []
    for k in steps:
        args, kw, mask = plans[k]
        u = fse_dp(*args, **kw).leader_policy
        free = kv.free[kv.row(k)].clone()
        free &= ~t.goal_mask
        mass.append(int((free & ((u[0] > 1e-9) & ~mask[0]).any(-1)).sum()))
    print("type 1 oracle plans, steps 0-15, free states at stage 0 with mass on a forbidden action:", mass)

    def run(shield):
        for k in steps:
            args, kw, mask = plans[k]
            fse_dp(*args, **kw, allowed=mask if shield else None)
    res = timed({"plain": lambda: run(False), "shielded": lambda: run(True)}, max(3, repeats // 3))
    print("16 plans (steps 0-15) CPU s min/median:", {k: f"{a:.3f}/{b:.3f}" for k, (a, b) in res.items()},
          f"ratio of minima {res['shielded'][0] / res['plain'][0]:.3f}, of medians {res['shielded'][1] / res['plain'][1]:.3f}")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=9)
    a = p.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    for rule in ("paper", "swept"):
        paper(rule, a.repeats)
    traffic(a.repeats)


if __name__ == "__main__":
    main()
