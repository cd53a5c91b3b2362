#!/usr/bin/env python3
"""Driving among traffic and on layouts never seen (SPEC 14, issue 26): success, crashes, steps, regret.

For each seed it does what the package's own commands do, through its API
(:func:`torchstack.runs.train_checkpoint`, :func:`torchstack.evaluation.evaluate_checkpoint`), on a scenario
with traffic (default ``configs/traffic.toml``)::

    python train.py --config CONFIG --seed S [--set KEY=VALUE ...] --ckpt OUT/sS.pt --no-progress
    python evaluate.py --ckpt OUT/sS.pt --starts all --schemes adapted,meta,oracle,driver-only --no-figures --out OUT/sS

With ``--unseen N`` the model is meta-trained on the random layouts that ``--set layouts.*`` asks for
and evaluated instead on N other random layouts (drawn with the same ranges and ``--unseen-seed``; none
is a training layout), each by ``evaluate.py --set obstacles=... --set traffic=...`` into
``OUT/sS/L{i}``. A run whose results.json exists is not run again. It then prints per type and scheme:
the share of drives that reach the goal and that crash, the mean steps and the mean regret against the
oracle (with its standard error over seeds), and the issue's targets (adapted, among traffic: >= 97 %
success per type, crashes <= 0.5 %; on layouts never seen: >= 95 %, <= 1 %).

    python experiments/traffic_study.py --seeds 5 --out experiments/out/traffic
    python experiments/traffic_study.py --seeds 5 --unseen 3 --out experiments/out/layouts \\
        --set layouts.count=16 --set layouts.obstacles=[2,4] --set layouts.vehicles=[1,3]

With ``--drives D`` each type drives D times in a row from seeded starts (``evaluate.py --drives D``, into
``OUT/sS/drivesD``), by default under ``online,adapted,meta,oracle``: the online scheme learns from her
drives among the vehicles (SPEC 12); the report adds the mean regret over the second half of the drives.

    python experiments/traffic_study.py --seeds 5 --drives 10 --out experiments/out/traffic
"""
import argparse
import contextlib
import dataclasses
import json
import math
import os
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from studies import run_then_report  # noqa: E402  (the studies' last step)

SCHEMES = "adapted,meta,oracle,driver-only"


def unseen_layouts(args) -> list:
    """``--unseen`` layouts: drawn like the training ones with another seed, none a training layout."""
    from torchstack.config import load_config
    from torchstack.game.layouts import draw_layouts
    config = load_config(args.config, args.set)
    seen = set(draw_layouts(config.scenario, config.layouts))
    pool = draw_layouts(config.scenario, dataclasses.replace(config.layouts, count=args.unseen + len(seen),
                                                             seed=args.unseen_seed))
    return [lay for lay in pool if lay not in seen][:args.unseen]


def schemes(args) -> str:
    return args.schemes or ("online,adapted,meta,oracle" if args.drives else SCHEMES)


def runs(args) -> list:
    """``(seed, checkpoint, output folder, evaluation's extra options)`` of every evaluation: the extra ``--set``
    overrides (``KEY=VALUE``) and the drives in a row (or None)."""
    out = []
    here = [f"drives{args.drives}"] if args.drives else []
    layouts = unseen_layouts(args) if args.unseen else [None]
    for s in range(args.seeds):
        ck = os.path.join(args.out, f"s{s}.pt")
        for i, lay in enumerate(layouts):
            sets = [] if lay is None else [f"obstacles={json.dumps([list(o) for o in lay.obstacles])}",
                                           f"traffic={json.dumps([list(c) for c in lay.traffic])}"]
            extra = {"overrides": sets, "drives": args.drives or None}
            out.append((s, ck, os.path.join(args.out, f"s{s}", *([f"L{i}"] if lay is not None else []), *here), extra))
    return out


def run(args):
    """Train (where its checkpoint is missing) and evaluate every run whose results.json is missing (a progress
    bar over them)."""
    import torch
    from tqdm import tqdm
    from tqdm.contrib import DummyTqdmFile

    from torchstack.evaluation import evaluate_checkpoint
    from torchstack.runs import run_config, train_checkpoint
    torch.set_default_dtype(torch.float64)
    data = os.path.join(args.out, "data")
    todo = [r for r in runs(args) if not os.path.exists(os.path.join(r[2], "results.json"))
            and not (args.only and str(r[0]) not in args.only.split(","))]
    for s, ck, out, extra in tqdm(todo, desc="traffic_study", unit="run"):
        if not os.path.exists(ck):  # trained under another name first: a killed run leaves no checkpoint here
            part = ck + ".partial"
            with contextlib.redirect_stdout(DummyTqdmFile(sys.stdout)):  # the training's report, above the bar
                status = train_checkpoint(run_config(args.config, args.set, seed=s), part,
                                          logdir=os.path.join(args.out, "runs"), data_dir=data, quiet=False)
            if status:
                raise SystemExit(f"traffic_study: training {part} failed (exit status {status})")
            os.replace(part, ck)
        evaluate_checkpoint(ck, config_file=args.config, overrides=extra["overrides"], drives=extra["drives"],
                            starts=args.starts, schemes=[x.strip() for x in schemes(args).split(",") if x.strip()],
                            data_dir=data, out=out,
                            progress=True)


def mean_se(xs: list) -> tuple:
    """The mean of ``xs`` and its standard error (nan where undefined)."""
    m = sum(xs) / len(xs) if xs else float("nan")
    se = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1) / len(xs)) if len(xs) > 1 else float("nan")
    return m, se


def report(args):
    rows, late = {}, {}
    for s, _, out, _ in runs(args):
        path = os.path.join(out, "results.json")
        if not os.path.exists(path):
            continue
        res = json.load(open(path))
        for r in res["summary"]:
            rows.setdefault((r["type"], r["scheme"]), {}).setdefault(s, []).append(r)
        for e in res["episodes"]:  # --drives: the second half of her drives
            if args.drives and e.get("drive", 0) > args.drives // 2 and e.get("regret") is not None:
                late.setdefault((e["type"], e["scheme"]), {}).setdefault(s, []).append(e["regret"])
    order = schemes(args).split(",")
    extra_col = " late regret |" if args.drives else ""
    print(f"| type | scheme | seeds | drives | success | crashed | mean steps | mean regret (± s.e. over seeds) |{extra_col}")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |" + (" --- |" if args.drives else ""))
    misses = []
    ok_min, crash_max = (0.95, 0.01) if args.unseen else (0.97, 0.005)
    for (k, scheme), by_seed in sorted(rows.items(), key=lambda kv: (kv[0][0], order.index(kv[0][1]))):
        rs = [r for v in by_seed.values() for r in v]
        n = sum(r["episodes"] for r in rs)
        ok, crash = sum(r["reached"] for r in rs) / n, sum(r.get("crashed", 0) for r in rs) / n
        steps = sum(r["mean_steps"] * r["episodes"] for r in rs) / n
        reg = []  # per seed: the mean regret over its drives on every layout
        for v in by_seed.values():
            m_eps = [(r["mean_regret"], r["episodes"]) for r in v if r["mean_regret"] is not None]
            if m_eps:
                reg.append(sum(m * e for m, e in m_eps) / sum(e for _, e in m_eps))
        m, se = mean_se(reg)
        tail = ""
        if args.drives:
            lm, lse = mean_se([sum(v) / len(v) for v in late.get((k, scheme), {}).values()])
            tail = f" {lm:.3f} ± {lse:.3f} |"
        print(f"| {k} | {scheme} | {len(by_seed)} | {n} | {100 * ok:.1f} % | {100 * crash:.2f} % | {steps:.2f} | "
              f"{m:.3f} ± {se:.3f} |{tail}")
        if scheme == "adapted" and (ok < ok_min or crash > crash_max):
            misses.append(f"type {k}: success {100 * ok:.1f} %, crashes {100 * crash:.2f} %")
    print(f"\ntargets (adapted: success >= {100 * ok_min:.0f} %, crashes <= {100 * crash_max:.1f} % per type):",
          "met" if not misses else "missed for " + "; ".join(misses))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=os.path.join(ROOT, "configs", "traffic.toml"))
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--starts", default="all")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="train.py's --set (repeatable)")
    p.add_argument("--unseen", type=int, default=0, help="evaluate on this many random layouts never seen")
    p.add_argument("--unseen-seed", type=int, default=999, help="seed of the layouts never seen")
    p.add_argument("--drives", type=int, default=0, help="D drives in a row per type (evaluate.py --drives D)")
    p.add_argument("--schemes", default=None, help=f"evaluate.py's --schemes (default {SCHEMES}; with --drives "
                   "online,adapted,meta,oracle)")
    p.add_argument("--out", default=os.path.join(ROOT, "experiments", "out", "traffic"))
    p.add_argument("--only", default=None, help="run only these seeds (a comma list; two such runs share the machine)")
    p.add_argument("--report", action="store_true", help="print the tables of the finished runs and stop")
    args = p.parse_args(argv)
    run_then_report(args, run, report)


if __name__ == "__main__":
    main()
