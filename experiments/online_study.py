#!/usr/bin/env python3
"""Online adaptation from her own drives (issue 18, SPEC 12): the schemes side by side.

For every driver set, seed, driver type and driver mode (argmax or sampled answers), one driver
drives ``--drives`` times in a row, each drive from a start drawn (seeded) from all starts, under

* ``info``: online adaptation with the information criterion (``online.weight``),
* ``none``: online adaptation without exploration,
* ``epsilon``: online adaptation with epsilon-mixing (``online.epsilon``),
* ``meta``: the meta model, not adapted,
* ``offline``: Alg. 3 on her decision trees (the privileged reference),

and the oracle (her true utility) from the same starts gives the regret. Each record (one JSON
line in OUT/records.jsonl) carries the drive index, start, reached, reward, regret, the number
of explored steps and of explored steps that were unsafe, the coefficient error and lambda-hat.
Meta checkpoints come from ``experiments/compare_models.py`` (residual, arrival):
``--ckpts 'experiments/out/final/paper/residual-arrival-s{seed}/meta.pt'``.

    python experiments/online_study.py --set-name paper --ckpts '.../s{seed}/meta.pt' --seeds 0,1,2,3,4
    python experiments/online_study.py --report OUT   # the tables of docs/results.md and a figure
"""
import argparse
import json
import math
import os
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)

import torch  # noqa: E402

SCHEMES = ("info", "none", "epsilon", "meta", "offline")


def run(args):
    from dataclasses import replace

    from torchstack.checkpoint import load_checkpoint
    from torchstack.config import load_config
    from torchstack.drive.online.assistant import OnlineAssistant
    from torchstack.drive.planning.drives import run_episode
    from torchstack.drive.planning.plans import make_plan
    from torchstack.game.scenario import build_tables, state_of
    from torchstack.learn.adaptation import adapt_parameters
    from torchstack.learn.features import effective_coefficients, true_coefficients
    from torchstack.learn.models import driver_model
    from torchstack.training import load_or_generate_data, training_pool

    torch.set_default_dtype(torch.float64)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "records.jsonl")
    done = set()
    if os.path.isfile(path):
        with open(path) as f:
            for line in f:
                r = json.loads(line)
                done.add((r["set"], r["seed"], r["type"], r["mode"], r["scheme"]))
    overrides = load_config(None, args.set).online if args.set else None
    for seed in [int(s) for s in args.seeds.split(",")]:
        ck = load_checkpoint(args.ckpts.format(seed=seed))
        cfg = ck["config"]
        online = overrides or cfg.online
        sc = cfg.scenario
        tables = build_tables(sc)
        model = driver_model(ck["model"], tables, cfg.train)
        records, _, _ = load_or_generate_data(cfg, tables, args.data_dir)
        pool = training_pool(cfg, records)
        obstacles = set(map(tuple, sc.obstacles))
        every = [s for s in range(sc.num_states) if tuple(state_of(sc, s)[:2]) not in obstacles
                 and not tables.goal_mask[s]]
        true_w = true_coefficients(tables)
        types = range(sc.num_types) if args.types is None else [int(t) - 1 for t in args.types.split(",")]
        for k in types:
            for mode in args.modes.split(","):
                g_starts = torch.Generator().manual_seed(1000 * seed + k)
                starts = [every[int(i)] for i in torch.randint(len(every), (args.drives,), generator=g_starts)]
                oracle = oracle_rewards(tables, k, starts, mode, cfg, args.oracle_samples, seed)
                for scheme in args.schemes.split(","):
                    if (args.set_name, seed, k + 1, mode, scheme) in done:
                        continue
                    gen = torch.Generator().manual_seed(7919 * seed + 31 * k + 1)
                    t0 = time.time()
                    out = []
                    if scheme in ("meta", "offline"):
                        params = ck["params"]
                        if scheme == "offline":
                            params = adapt_parameters(model, params, pool.of_type(k), cfg.adapt, gen)
                        plan = make_plan(tables, model.utility(params), k)
                        w = model.coefficients(params) if model.kind != "tabular" else None
                        for d, s in enumerate(starts):
                            ep = run_episode(tables, plan, k, s, cfg.step_limit, cfg.plan.planner_action, mode, gen)
                            out.append(dict(drive=d + 1, start=s, reached=ep.reached, reward=ep.total_reward,
                                            steps=ep.steps, explored=0, unsafe_explored=0,
                                            w=None if w is None else w.tolist(),
                                            lam_hat=sc.lam, rows=0))
                    else:
                        assistant = OnlineAssistant(tables, model, ck["params"], replace(online, explore=scheme),
                                                    cfg.adapt, cfg.plan)
                        for d, s in enumerate(starts):
                            ep = assistant.drive(k, s, gen, mode)
                            out.append(dict(drive=d + 1, start=s, reached=ep.reached, reward=ep.total_reward,
                                            steps=ep.steps, explored=sum(ep.explored),
                                            unsafe_explored=sum(e and u for e, u in zip(ep.explored, ep.unsafe)),
                                            w=assistant.coefficients().tolist(), lam_hat=assistant.lam_hat,
                                            rows=len(assistant.rows)))
                    with open(path, "a") as f:
                        for r in out:
                            err = None
                            if r["w"] is not None and not math.isnan(float(true_w[k, 0])):
                                err = float((effective_coefficients(torch.tensor(r["w"]))
                                             - effective_coefficients(true_w[k])).norm())
                            f.write(json.dumps({"set": args.set_name, "seed": seed, "type": k + 1, "mode": mode,
                                                "scheme": scheme, **r, "regret": oracle[r["drive"] - 1] - r["reward"],
                                                "coef_error": err, "weight": online.weight}) + "\n")
                    print(f"{args.set_name} s{seed} type {k + 1} {mode} {scheme}: cumulative regret "
                          f"{sum(oracle[r['drive'] - 1] - r['reward'] for r in out):.2f}, "
                          f"explored {sum(r['explored'] for r in out)}, {time.time() - t0:.0f}s", flush=True)


def oracle_rewards(tables, k, starts, mode, cfg, samples, seed):
    """Her reward under the oracle plan from each start: the drive itself (argmax), or the mean of
    ``samples`` sampled drives (sampled answers: the regret is then against her expected reward)."""
    from torchstack.drive.planning.drives import run_episode
    from torchstack.drive.planning.plans import make_plan
    plan = make_plan(tables, tables.driver_reward[k], k)
    gen = torch.Generator().manual_seed(seed)
    n = 1 if mode == "argmax" else samples
    return [sum(run_episode(tables, plan, k, s, cfg.step_limit, cfg.plan.planner_action, mode, gen).total_reward
                for _ in range(n)) / n for s in starts]


def report(folder):
    """The table of every run under ``folder`` (one sub-folder per run: a driver set with its options);
    a run's schemes are told apart by the sub-folder's last part (``paper-argmax-lam``: ``info+lam``)."""
    rows = []
    for name in sorted(os.listdir(folder)):
        p = os.path.join(folder, name, "records.jsonl")
        if os.path.isfile(p):
            tag = name.rsplit("-", 1)[-1]
            with open(p) as f:
                for line in f:
                    r = json.loads(line)
                    if tag not in ("main", "eps") and "-" in name:
                        r["scheme"] = f"{r['scheme']}+{tag}"
                    rows.append(r)
    groups, seen = {}, set()
    for r in rows:  # a record written twice (two runs of the same case side by side) counts once
        key = (r["set"], r["mode"], r["type"], r["scheme"], r["seed"], r["drive"])
        if key not in seen:
            seen.add(key)
            groups.setdefault(key[:4], []).append(r)
    print("| set | driver | type | scheme | seeds | cumulative regret (20 drives) | drive-20 regret | success | explored steps | unsafe explored | coef error at 20 |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    order = lambda k: (k[0], k[1], k[2], SCHEMES.index(k[3]) if k[3] in SCHEMES else 9, k[3])  # noqa: E731
    for key in sorted(groups, key=order):
        g = groups[key]
        seeds = sorted({r["seed"] for r in g})
        cum = [sum(r["regret"] for r in g if r["seed"] == s) for s in seeds]
        last = [r["regret"] for r in g if r["drive"] == max(x["drive"] for x in g)]
        succ = sum(r["reached"] for r in g) / len(g)
        errs = [r["coef_error"] for r in g if r["drive"] == max(x["drive"] for x in g) and r["coef_error"] is not None]
        m, se = _mean_se(cum)
        print(f"| {key[0]} | {key[1]} | {key[2]} | {key[3]} | {len(seeds)} | {m:.2f} ± {se:.2f} | {sum(last) / len(last):.2f} "
              f"| {succ:.3f} | {sum(r['explored'] for r in g)} | {sum(r['unsafe_explored'] for r in g)} | "
              f"{(sum(errs) / len(errs)) if errs else float('nan'):.2f} |")
    return groups


def compact(groups):
    """One row per driver: the cumulative regret over the drives per scheme (mean ± standard error
    over seeds, [seeds]), the lowest success per drive of ``info``, and its explored and unsafe steps."""
    schemes = [x for x in (*SCHEMES, "info+lam") if any(k[3] == x for k in groups)]
    print("\n| set | driver | type | " + " | ".join(schemes) + " | info: explored steps / unsafe |")
    print("| --- | --- | --- | " + " | ".join("---" for _ in schemes) + " | --- |")
    for name, mode, t in sorted({k[:3] for k in groups}):
        cells = []
        for sch in schemes:
            rows = groups.get((name, mode, t, sch))
            if not rows:
                cells.append("-")
                continue
            seeds = sorted({r["seed"] for r in rows})
            m, se = _mean_se([sum(r["regret"] for r in rows if r["seed"] == x) for x in seeds])
            cells.append(f"{m:.1f} ± {se:.1f} [{len(seeds)}]" if len(seeds) > 1 else f"{m:.1f} [1]")
        info = groups.get((name, mode, t, "info"), [])
        extra = f"{sum(r['explored'] for r in info)} / {sum(r['unsafe_explored'] for r in info)}" if info else "-"
        print(f"| {name} | {mode} | {t} | " + " | ".join(cells) + f" | {extra} |")


def targets(groups, scheme="info"):
    """The issue's targets per driver set and mode, for ``scheme`` against meta and offline: per driver
    (mean over seeds) the cumulative regret over the drives; for drivers whose meta regret is >= 0.3
    per drive, whether ``scheme``'s is at most half of meta's; for the others, what it costs over
    meta in all; drive-20 regret against offline's; the worst per-drive success gap to meta; unsafe
    explored steps."""
    def mean_cum(rows):
        seeds = sorted({r["seed"] for r in rows})
        return sum(r["regret"] for r in rows) / len(seeds), seeds
    print(f"\n| set | driver | type | meta regret per drive | {scheme} cumulative / meta cumulative | target | met "
          f"| last-drive regret {scheme} / offline | worst success gap per drive (points) | unsafe explored |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for (name, mode, t, sch) in sorted(groups):
        if sch != scheme or (name, mode, t, "meta") not in groups:
            continue
        mine, meta = groups[(name, mode, t, sch)], groups[(name, mode, t, "meta")]
        seeds = sorted({r["seed"] for r in mine})
        meta = [r for r in meta if r["seed"] in seeds]
        c_mine, _ = mean_cum(mine)
        c_meta, _ = mean_cum(meta)
        D = max(r["drive"] for r in mine)
        per_drive_meta = c_meta / D
        if per_drive_meta >= 0.3:
            goal, met = "<= half of meta", c_mine <= 0.5 * c_meta
        else:
            goal, met = "costs <= 1.0 over meta", c_mine - c_meta <= 1.0
        off = [r for r in groups.get((name, mode, t, "offline"), []) if r["seed"] in seeds and r["drive"] == D]
        last = [r["regret"] for r in mine if r["drive"] == D]
        last_s = f"{sum(last) / len(last):.2f} / " + (f"{sum(r['regret'] for r in off) / len(off):.2f}" if off else "-")
        gaps = []
        for d in range(1, D + 1):
            a = [r["reached"] for r in mine if r["drive"] == d]
            b = [r["reached"] for r in meta if r["drive"] == d]
            if a and b:
                gaps.append(100 * (sum(b) / len(b) - sum(a) / len(a)))
        print(f"| {name} | {mode} | {t} | {per_drive_meta:.2f} | {c_mine:.2f} / {c_meta:.2f} | {goal} | "
              f"{'yes' if met else 'no'} | {last_s} | {max(gaps):.0f} | {sum(r['unsafe_explored'] for r in mine)} |")


def figures(groups, folder):
    """Per driver set and mode: regret and coefficient error per drive (mean over seeds and types)."""
    from torchstack.plots import save_curves_figure
    sets = sorted({(k[0], k[1]) for k in groups})
    for name, mode in sets:
        for key, label, fname in (("regret", "regret per drive", "regret"),
                                  ("coef_error", "coefficient error (effective)", "coefficients"),
                                  ("lam_hat", "lambda-hat", "lambda")):
            curves = {}
            for (s, m, t, scheme), rows in groups.items():
                if (s, m) != (name, mode) or any(r.get(key) is None for r in rows):
                    continue
                if key != "regret" and scheme in ("meta", "offline"):
                    continue
                for seed in sorted({r["seed"] for r in rows}):
                    series = [r[key] for r in sorted(rows, key=lambda r: r["drive"]) if r["seed"] == seed]
                    curves.setdefault(scheme, []).append(series)
            if curves and (key != "lam_hat" or any(len({round(x,
                                                              6) for c in v for x in c}) > 1 for v in curves.values())):
                n = min(len(c) for v in curves.values() for c in v)
                save_curves_figure(os.path.join(folder, f"{name}-{mode}-{fname}.png"),
                                   {k: [c[:n] for c in v] for k, v in curves.items()}, xlabel="drive", ylabel=label,
                                   title=f"{name}, {mode} driver: {label} (over seeds and types)")


def _mean_se(xs):
    n = len(xs)
    m = sum(xs) / n
    se = math.sqrt(sum((x - m) ** 2 for x in xs) / (n - 1) / n) if n > 1 else float("nan")
    return m, se


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--set-name", default="paper")
    p.add_argument("--ckpts", help="meta checkpoint per seed, with {seed}")
    p.add_argument("--seeds", default="0,1,2,3,4")
    p.add_argument("--types", help="1-based types (default all)")
    p.add_argument("--modes", default="argmax", help="argmax,sample")
    p.add_argument("--schemes", default=",".join(SCHEMES))
    p.add_argument("--drives", type=int, default=20)
    p.add_argument("--oracle-samples", type=int, default=20)
    p.add_argument("--set", action="append", default=[], help="online.KEY=VALUE")
    p.add_argument("--data-dir", default="experiments/out/data")
    p.add_argument("--out", default="experiments/out/online")
    p.add_argument("--report", metavar="FOLDER")
    args = p.parse_args(argv)
    if args.report:
        groups = report(args.report)
        compact(groups)
        for scheme in sorted({k[3] for k in groups} - {"meta", "offline"}):
            targets(groups, scheme)
        figures(groups, args.report)
        return
    run(args)


if __name__ == "__main__":
    main()
