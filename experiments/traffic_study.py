#!/usr/bin/env python3
"""Driving among traffic (SPEC 14, issue 26): success, crashes, steps and regret over seeds.

For each seed it runs the package's own commands on a scenario with traffic (default
``configs/traffic.toml``)::

    python train.py --config CONFIG --seed S --ckpt OUT/sS.pt --no-progress
    python evaluate.py --ckpt OUT/sS.pt --starts all --schemes adapted,meta,oracle,driver-only --no-figures --out OUT/sS

(a seed whose results.json exists is not run again), then prints per type and scheme: the share of
drives that reach the goal and that crash, the mean steps and the mean regret against the oracle
(with its standard error over seeds), and the issue's targets (adapted: >= 97 % success per type,
crashes <= 0.5 %).

    python experiments/traffic_study.py --seeds 5 --out experiments/out/traffic
"""
import argparse
import json
import math
import os
import subprocess
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
SCHEMES = "adapted,meta,oracle,driver-only"


def run(args):
    for s in range(args.seeds):
        ck, out = os.path.join(args.out, f"s{s}.pt"), os.path.join(args.out, f"s{s}")
        if os.path.exists(os.path.join(out, "results.json")):
            continue
        common = ["--data-dir", os.path.join(args.out, "data")]
        subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--config", args.config, "--seed", str(s),
                        "--ckpt", ck, "--no-progress", "--logdir", os.path.join(args.out, "runs"), *common], check=True)
        subprocess.run([sys.executable, os.path.join(ROOT, "evaluate.py"), "--ckpt", ck, "--starts", args.starts,
                        "--schemes", SCHEMES, "--no-figures", "--out", out, *common], check=True,
                       stdout=subprocess.DEVNULL)


def report(args):
    rows = {}
    for s in range(args.seeds):
        path = os.path.join(args.out, f"s{s}", "results.json")
        if not os.path.exists(path):
            continue
        for r in json.load(open(path))["summary"]:
            rows.setdefault((r["type"], r["scheme"]), []).append(r)
    print(f"| type | scheme | seeds | success | crashed | mean steps | mean regret (± s.e. over seeds) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    misses = []
    for (k, scheme), rs in sorted(rows.items(), key=lambda kv: (kv[0][0], SCHEMES.split(",").index(kv[0][1]))):
        n = sum(r["episodes"] for r in rs)
        ok, crash = sum(r["reached"] for r in rs) / n, sum(r.get("crashed", 0) for r in rs) / n
        steps = sum(r["mean_steps"] * r["episodes"] for r in rs) / n
        reg = [r["mean_regret"] for r in rs if r["mean_regret"] is not None]
        m = sum(reg) / len(reg) if reg else float("nan")
        se = math.sqrt(sum((x - m) ** 2 for x in reg) / (len(reg) - 1) / len(reg)) if len(reg) > 1 else float("nan")
        print(f"| {k} | {scheme} | {len(rs)} | {100 * ok:.1f} % | {100 * crash:.2f} % | {steps:.2f} | {m:.3f} ± {se:.3f} |")
        if scheme == "adapted" and (ok < 0.97 or crash > 0.005):
            misses.append(f"type {k}: success {100 * ok:.1f} %, crashes {100 * crash:.2f} %")
    print("\ntargets (adapted: success >= 97 %, crashes <= 0.5 % per type):", "met" if not misses else
          "missed for " + "; ".join(misses))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=os.path.join(ROOT, "configs", "traffic.toml"))
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--starts", default="all")
    p.add_argument("--out", default=os.path.join(ROOT, "experiments", "out", "traffic"))
    p.add_argument("--report", action="store_true", help="print the tables of the finished seeds and stop")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    if not args.report:
        run(args)
    report(args)


if __name__ == "__main__":
    main()
