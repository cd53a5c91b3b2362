#!/usr/bin/env python3
"""The assistant in highway-env (SPEC 15, issue 27): success, crashes, time, her utility and the
abstraction's mismatch, under the swept lane-change rule and under SPEC 2's.

For each scenario and seed it trains the default model as the package's own command does (or reuses a
checkpoint), then drives every type from a sample of starts in highway-env, through the package's API
(:func:`torchstack.runs.train_checkpoint`, :func:`torchstack.evaluation.evaluate_checkpoint`)::

    python train.py [--config CONFIG] --seed S --ckpt OUT/NAME/sS.pt --no-progress
    python evaluate.py --ckpt OUT/NAME/sS.pt --sim highway --starts STARTS --schemes adapted,meta,oracle,driver-only \\
        [--set highway.lane_change=paper] --no-figures --out OUT/NAME/sS/RULE

``STARTS``: ``--starts-per-type`` states drawn (seeded) from the road's free cells at speed 0. A run whose
results.json exists is not run again. It prints, per scenario, rule, type and scheme: drives, success,
crashes, mean steps, mean regret against the oracle (± s.e. over seeds), the share of steps whose next
state or crash differs from the game's prediction and the mean seconds per drive.

    python experiments/highway_study.py --seeds 3 --out experiments/out/highway
    python experiments/highway_study.py --seeds 3 --online 10 --scenarios paper,drivers   # learning online there
    python experiments/highway_study.py --seeds 3 --scenarios paper --rules swept --train-set 'goal=[9,0]' \
        --tag region                                   # the paper's road with its goal cell at any speed (SPEC 20)
"""
import argparse
import json
import os
import random
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from studies import run_then_report  # noqa: E402  (the studies' last step)
from traffic_study import mean_se  # noqa: E402  (the same statistics)

SCHEMES = "adapted,meta,oracle,driver-only"
SCENARIOS = {"paper": None, "traffic": os.path.join(ROOT, "configs", "traffic.toml"),
             "drivers": os.path.join(ROOT, "configs", "highway_drivers.toml")}
"""The paper's road with its types; configs/traffic.toml; the paper's road with highway-env's drivers."""


def starts(config_path, n: int, seed: int) -> str:
    """``n`` free cells at speed 0 (off the obstacles, the cars and the goal), as evaluate.py's --starts list."""
    from torchstack.config import load_config
    sc = load_config(config_path).scenario
    taken = {tuple(o) for o in sc.obstacles} | {tuple(c[:2]) for c in sc.traffic} | set(sc.goal_cells())
    free = [(p, y) for p in range(sc.positions) for y in range(sc.lanes) if (p, y) not in taken]
    pick = random.Random(seed).sample(free, min(n, len(free)))
    return ";".join(f"{p},{y},0" for p, y in sorted(pick))


def runs(args):
    for name in args.scenarios.split(","):
        for s in range(args.seeds):
            for rule in args.rules.split(","):
                yield name, s, rule, os.path.join(args.out, name, f"s{s}", rule + (f"-{args.tag}" if args.tag else ""))


def run(args):
    """Train (where its checkpoint is missing) and evaluate every run whose results.json is missing (a progress
    bar over them)."""
    import torch
    from tqdm import tqdm

    from torchstack.evaluation import evaluate_checkpoint
    from torchstack.runs import run_config, train_checkpoint
    torch.set_default_dtype(torch.float64)
    todo = [r for r in runs(args) if not os.path.exists(os.path.join(r[3], "results.json"))]
    for name, s, rule, out in tqdm(todo, desc="highway_study", unit="run"):
        cfg = SCENARIOS[name]
        data = os.path.join(args.out, name, "data")
        ck = os.path.join(args.out, name, f"s{s}" + (f"-{args.tag}" if args.train_set else "") + ".pt")
        if not os.path.exists(ck):
            part = ck + ".partial"
            status = train_checkpoint(run_config(cfg, args.train_set, seed=s), part, logdir=os.path.join(args.out, name, "runs"),
                                      data_dir=data)
            if status:
                raise SystemExit(f"highway_study: training {part} failed (exit status {status})")
            os.replace(part, ck)
        if rule == "online":  # D drives in a row per type from seeded starts, learning online (SPEC 12)
            how = {"schemes": ["online", "adapted", "meta", "oracle"], "drives": args.online, "seed": 1000 + s}
            sets = []
        else:
            how = {"starts": starts(cfg, args.starts_per_type, 1000 + s), "schemes": SCHEMES.split(",")}
            sets = [f"highway.lane_change={rule}"]
        evaluate_checkpoint(ck, sim="highway", config_file=cfg, overrides=[*sets, *args.train_set, *args.set],
                            data_dir=data, out=out, progress=True, **how)


def report(args):
    rows = {}
    for name, s, rule, out in runs(args):
        path = os.path.join(out, "results.json")
        if os.path.exists(path):
            for r in json.load(open(path))["summary"]:
                rows.setdefault((name, rule, r["type"], r["scheme"]), []).append(r)
    print("| scenario | lane change | type | scheme | seeds | drives | success | crashed | mean steps | "
          "mean regret (± s.e. over seeds) | mismatched steps | seconds per drive |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    order = ["online", *SCHEMES.split(",")]
    for (name, rule, k, scheme), rs in sorted(rows.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2],
                                                                          order.index(kv[0][3]))):
        n = sum(r["episodes"] for r in rs)
        ok, crash = sum(r["reached"] for r in rs) / n, sum(r["crashed"] for r in rs) / n
        steps = sum(r["mean_steps"] * r["episodes"] for r in rs) / n
        m, se = mean_se([r["mean_regret"] for r in rs if r["mean_regret"] is not None])
        mism = sum(r["mismatched_steps"] for r in rs) / max(sum(r["steps_total"] for r in rs), 1)
        secs = sum(r["mean_seconds"] * r["episodes"] for r in rs) / n
        print(f"| {name} | {rule} | {k} | {scheme} | {len(rs)} | {n} | {100 * ok:.1f} % | {100 * crash:.1f} % | "
              f"{steps:.2f} | {m:.3f} ± {se:.3f} | {100 * mism:.1f} % | {secs:.2f} |")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--scenarios", default="paper,traffic,drivers")
    p.add_argument("--rules", default="swept,paper", help="highway.lane_change values to plan with")
    p.add_argument("--starts-per-type", type=int, default=20)
    p.add_argument("--out", default=os.path.join(ROOT, "experiments", "out", "highway"))
    p.add_argument("--report", action="store_true", help="print the table of the finished runs and stop")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="passed on to evaluate.py (e.g. adapt.plan_choice=guarded for checkpoints made before it)")
    p.add_argument("--train-set", action="append", default=[], metavar="KEY=VALUE",
                   help="a config override of the training too (e.g. goal=[9,0]: the scenario its checkpoint plays; "
                        "with --tag, whose name its checkpoint takes)")
    p.add_argument("--tag", default="", help="a suffix of the runs' folders (OUT/NAME/sS/RULE-TAG), for a variant")
    p.add_argument("--online", type=int, metavar="D", help="instead: D drives in a row per type from seeded starts "
                   "with the online scheme beside adapted, meta and the oracle")
    args = p.parse_args(argv)
    if args.online:
        args.rules = "online"
    run_then_report(args, run, report)


if __name__ == "__main__":
    main()
