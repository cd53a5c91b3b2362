#!/usr/bin/env python3
"""The assistant in Eclipse SUMO among SUMO's own traffic (SPEC 21, issue 44 items 4, 5 and 8): success, crashes, her
time to collision, refused lane changes and seconds, beside driver-only and SUMO's own driver of her car.

For each goal (``stop``: the paper's [9, 0, 0]; ``region``: SPEC 20's [9, 0] at any speed; ``sumo_stop``,
``sumo_region``: the same with SUMO's own drivers as her, configs/sumo_drivers.toml) and seed s it trains the
default model on the paper's road with that goal and those drivers, as the package's own command does (or reuses
its checkpoint), then drives every type in SUMO among SUMO's own flows (``sumo.traffic = "flows"``, ``--flow`` cars an hour) from
``--starts-per-type`` free cells at speed 0 drawn with seed 768432 + s (the same starts under every scheme), once per
start for each driver of ``--drivers``, through the package's API::

    python train.py [--config configs/sumo_drivers.toml] [--set goal=[9,0]] --seed 768432+S --ckpt OUT/checkpoints/GOAL-sS.pt
    python evaluate.py --ckpt OUT/checkpoints/GOAL-sS.pt --sim sumo --set sumo.traffic=flows [--set goal=[9,0]] \\
        --starts STARTS --schemes adapted,meta,oracle,driver-only,sumo --driver DRIVER --seed 768432+S \\
        --out OUT/GOAL/sS/DRIVER

A run whose results.json exists is not run again (the study resumes). It prints, per goal, driver and scheme (pooled
over types and seeds): drives, success, crashes, the drives whose smallest time to collision is under 1.5 s (SUMO's
SSM device), the smallest, refused lane changes, mean steps, the mean regret against the oracle (± s.e. over seeds)
and the seconds per drive and per 15 steps (wall time of the drive, planning included); per type the success of every
scheme; then issue 44's targets, met or missed.

    OMP_NUM_THREADS=1 python experiments/sumo_study.py --seeds 5 --out experiments/out/sumo
    python experiments/sumo_study.py --seeds 5 --out experiments/out/sumo --report
"""
import argparse
import json
import os
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from highway_study import starts  # noqa: E402  (the same starts: free cells at speed 0)
from studies import run_then_report  # noqa: E402  (the studies' last step)
from traffic_study import mean_se  # noqa: E402  (the same statistics)

from torchstack.evaluation.records import SHORT_TTC  # noqa: E402  (a near miss: under 1.5 s)

BASE_SEED = 768432
SUMO_DRIVERS = os.path.join(ROOT, "configs", "sumo_drivers.toml")
GOALS = {"stop": (None, []), "region": (None, ["goal=[9,0]"]),
         "sumo_stop": (SUMO_DRIVERS, []), "sumo_region": (SUMO_DRIVERS, ["goal=[9,0]"])}
"""name -> (config file, overrides): the paper's types with the paper's goal, a stop at [9, 0, 0], and with SPEC 20's
goal cell [9, 0] at any speed (the road's last position); SUMO's own drivers as her (configs/sumo_drivers.toml, the
paper's road under swept_own) with the same two goals."""
SCHEMES = ("adapted", "meta", "oracle", "driver-only", "sumo")


def runs(args):
    for goal in args.goals.split(","):
        if goal not in GOALS:
            raise SystemExit(f"--goals: unknown goal {goal!r} (choose from {', '.join(GOALS)})")
        for s in range(args.seeds):
            for driver in args.drivers.split(","):
                yield goal, s, driver, os.path.join(args.out, goal, f"s{s}", driver)


def checkpoint(args, goal: str, s: int) -> str:
    """The checkpoint of ``goal`` and seed ``s``, trained here first where it is missing."""
    from torchstack.runs import run_config, train_checkpoint
    ck = os.path.join(args.out, "checkpoints", f"{goal}-s{s}.pt")
    if not os.path.exists(ck):
        os.makedirs(os.path.dirname(ck), exist_ok=True)
        part = ck + ".partial.pt"  # a killed run leaves no checkpoint under the final name
        config_file, overrides = GOALS[goal]
        status = train_checkpoint(run_config(config_file, overrides, seed=BASE_SEED + s), part,
                                  logdir=os.path.join(args.out, "runs"), data_dir=os.path.join(args.out, "data"),
                                  progress=False)
        if status:
            raise SystemExit(f"sumo_study: training {goal} seed {s} failed (exit status {status})")
        os.replace(part, ck)
    return ck


def run(args):
    """Train (where a checkpoint is missing) and evaluate every run whose results.json is missing."""
    import torch
    from tqdm import tqdm

    from torchstack.evaluation import evaluate_checkpoint
    torch.set_num_threads(args.threads)
    todo = [r for r in runs(args) if not os.path.exists(os.path.join(r[3], "results.json"))]
    bar = tqdm(todo, desc="sumo_study", unit="run")
    for goal, s, driver, out in bar:
        bar.set_postfix_str(f"{goal} s{s} {driver}")
        ck = checkpoint(args, goal, s)
        config_file, overrides = GOALS[goal]
        t0, w0 = time.process_time(), time.time()
        evaluate_checkpoint(ck, sim="sumo", config_file=config_file,
                            overrides=[*overrides, "sumo.traffic=flows", f"sumo.flow_per_hour={args.flow:g}"],
                            schemes=list(SCHEMES), starts=starts(None, args.starts_per_type, BASE_SEED + s),
                            driver=driver, episodes=1, seed=BASE_SEED + s, data_dir=os.path.join(args.out, "data"),
                            out=out)
        with open(os.path.join(out, "time.json"), "w") as f:
            json.dump({"cpu_s": time.process_time() - t0, "wall_s": time.time() - w0}, f)


def load(args) -> dict:
    """``{(goal, seed, driver): results}`` of the finished runs."""
    done = {}
    for goal, s, driver, out in runs(args):
        path = os.path.join(out, "results.json")
        if os.path.exists(path):
            with open(path) as f:
                done[(goal, s, driver)] = json.load(f)
    return done


def pooled(done: dict, goal: str, driver: str, scheme: str, k: int | None = None) -> dict | None:
    """The drives of one goal, driver and scheme (and type ``k``, 1-based) pooled over seeds."""
    acc = {"seeds": 0, "drives": 0, "reached": 0, "crashed": 0, "short": 0, "ttc": [], "refused": 0, "steps": 0,
           "seconds": 0.0, "per_step": [], "regret": []}
    for (g, s, d), res in sorted(done.items()):
        if (g, d) != (goal, driver):
            continue
        eps = [e for e in res["episodes"] if e["scheme"] == scheme and (k is None or e["type"] == k)]
        if not eps:
            continue
        oracle = {(e["type"], tuple(e["start"])): e["reward"] for e in res["episodes"] if e["scheme"] == "oracle"}
        acc["seeds"] += 1
        acc["drives"] += len(eps)
        for e in eps:
            acc["reached"] += int(e["reached"])
            acc["crashed"] += int(e["crashed"])
            ttc = e.get("min_ttc")
            acc["short"] += int(ttc is not None and ttc < SHORT_TTC)
            if ttc is not None:
                acc["ttc"].append(ttc)
            acc["refused"] += e.get("refused", 0)
            acc["steps"] += e["steps"]
            acc["seconds"] += e["seconds"]
            if e["steps"]:
                acc["per_step"].append(e["seconds"] / e["steps"])
        acc["regret"].append(sum(oracle[(e["type"], tuple(e["start"]))] - e["reward"] for e in eps) / len(eps))
    return acc if acc["drives"] else None


def pct(n: int, d: int) -> str:
    return f"{100 * n / d:.1f} %" if d else "–"


def report(args) -> None:
    done = load(args)
    goals, drivers = args.goals.split(","), args.drivers.split(",")
    print(f"{len(done)} runs done\n")
    print("| goal | driver | scheme | seeds | drives | success | crashed | min TTC < 1.5 s | smallest min TTC (s) | "
          "refused | mean steps | regret (± s.e. over seeds) | seconds per drive | seconds per 15 steps |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    verdicts = []
    for goal in goals:
        for driver in drivers:
            for scheme in SCHEMES:
                a = pooled(done, goal, driver, scheme)
                if a is None:
                    continue
                n = a["drives"]
                m, se = mean_se(a["regret"])
                low = f"{min(a['ttc']):.2f}" if a["ttc"] else "–"
                per15 = 15 * sum(a["per_step"]) / len(a["per_step"]) if a["per_step"] else float("nan")
                print(f"| {goal} | {driver} | {scheme} | {a['seeds']} | {n} | {pct(a['reached'], n)} | "
                      f"{pct(a['crashed'], n)} | {pct(a['short'], n)} | {low} | {a['refused']} | "
                      f"{a['steps'] / n:.2f} | {m:.3f} ± {se:.3f} | {a['seconds'] / n:.2f} | {per15:.2f} |")
                if scheme in ("adapted", "meta", "oracle"):
                    verdicts.append((goal, driver, scheme, a, per15))
    print("\nSuccess per type (pooled over seeds; adapted / meta / oracle / driver-only / sumo):\n")
    print("| goal | driver | type | " + " | ".join(SCHEMES) + " |")
    print("| --- | --- | --- |" + " --- |" * len(SCHEMES))
    worst = {}
    for goal in goals:
        for driver in drivers:
            for k in range(1, 6):
                cells = []
                for scheme in SCHEMES:
                    a = pooled(done, goal, driver, scheme, k)
                    cells.append("–" if a is None else pct(a["reached"], a["drives"]))
                    if a is not None and scheme in ("adapted", "meta", "oracle"):
                        key = (goal, driver, scheme)
                        worst[key] = min(worst.get(key, 1.0), a["reached"] / a["drives"])
                if any(c != "–" for c in cells):
                    print(f"| {goal} | {driver} | {k} | " + " | ".join(cells) + " |")
    print("\nIssue 44's targets (the assisted schemes among SUMO's traffic):\n")
    for goal, driver, scheme, a, per15 in verdicts:
        n = a["drives"]
        ok = worst[(goal, driver, scheme)] >= 0.95
        print(f"- {goal}, {driver}, {scheme}: every type >= 95 %: {'met' if ok else 'missed'} (worst type "
              f"{100 * worst[(goal, driver, scheme)]:.1f} %); no crash: {'met' if a['crashed'] == 0 else 'missed'} "
              f"({a['crashed']} of {n}); min TTC >= 1.5 s on >= 99 %: "
              f"{'met' if a['short'] <= 0.01 * n else 'missed'} ({pct(n - a['short'], n)}); a 15-step drive <= 2 s: "
              f"{'met' if per15 <= 2 else 'missed'} ({per15:.2f} s wall)")
    cpu = [json.load(open(os.path.join(out, "time.json")))["cpu_s"] for g, s, d, out in runs(args)
           if os.path.exists(os.path.join(out, "time.json"))]
    if cpu:
        print(f"\nCPU: {sum(cpu) / 60:.1f} min over {len(cpu)} runs")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--goals", default=",".join(GOALS), help=f"of {', '.join(GOALS)}")
    p.add_argument("--drivers", default="argmax,sample", help="evaluate.py's --driver values")
    p.add_argument("--starts-per-type", type=int, default=20)
    p.add_argument("--flow", type=float, default=900.0, help="SUMO's cars an hour (sumo.flow_per_hour)")
    p.add_argument("--threads", type=int, default=1, help="torch's threads (default 1)")
    p.add_argument("--out", default=os.path.join(ROOT, "experiments", "out", "sumo"))
    p.add_argument("--report", action="store_true", help="print the tables of the finished runs and stop")
    args = p.parse_args(argv)
    run_then_report(args, run, report)


if __name__ == "__main__":
    main()
