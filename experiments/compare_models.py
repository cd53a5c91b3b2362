#!/usr/bin/env python3
"""The driver models side by side, several seeds, both goal semantics, every start state.

``python experiments/compare_models.py --seeds 5`` runs, for each model (tabular, features,
residual), goal semantics and seed (768432 + s), what the package's own commands do, through its API
(:func:`torchstack.runs.train_checkpoint`, :func:`torchstack.evaluation.evaluate_checkpoint`)::

    python train.py --set train.model=M --set goal_reward=G --seed S --ckpt OUT/M-G-sS/meta.pt
    python evaluate.py --ckpt OUT/M-G-sS/meta.pt --starts all --no-figures --out OUT/M-G-sS

``--set KEY=VALUE`` (repeatable) is passed on to the training (e.g. a residual penalty to compare);

(a run whose results.json exists is not repeated); the model ``tabular+offsets`` evaluates the
tabular checkpoint with ``--offsets-from`` the features checkpoint of the same seed (both must have
run). Then it prints per model and semantics the
success rate over all start states per type and scheme (mean over seeds), the driver's mean
accumulated reward and regret against the oracle, and how often adapted and oracle agree on
reaching the goal. ``--config`` runs another scenario; ``--report-only`` only aggregates.
"""
import argparse
import contextlib
import glob
import json
import os
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)


def runs(args):
    for model in args.models.split(","):
        for goal in args.goals.split(","):
            for s in range(args.seeds):
                yield model, goal, s, os.path.join(args.out, f"{model}-{goal}-s{s}")


def run(args):
    """Train and evaluate every run whose results.json is missing (a progress bar over them)."""
    import torch
    from tqdm import tqdm
    from tqdm.contrib import DummyTqdmFile

    from torchstack.evaluation import evaluate_checkpoint
    from torchstack.runs import run_config, train_checkpoint
    torch.set_default_dtype(torch.float64)
    todo = [r for r in runs(args) if not os.path.isfile(os.path.join(r[3], "results.json"))]
    for model, goal, s, folder in tqdm(todo, desc="compare_models", unit="run"):
        ck = os.path.join(folder, "meta.pt")
        if model == "tabular+offsets":
            pair = [os.path.join(args.out, f"{m}-{goal}-s{s}", "meta.pt") for m in ("tabular", "features")]
            evaluate_checkpoint(pair[0], config_file=args.config, data_dir=args.data_dir, offsets_from=pair[1],
                                starts="all", out=folder, progress=True)
            tqdm.write(f"done: {folder}")
            sys.stdout.flush()
            continue
        config = run_config(args.config, [*args.set, f"train.model={model}", f"goal_reward={goal}"],
                            seed=args.base_seed + s)
        with contextlib.redirect_stdout(DummyTqdmFile(sys.stdout)):  # the training's report, above the bar
            status = train_checkpoint(config, ck, logdir=os.path.join(folder, "runs"), data_dir=args.data_dir,
                                      quiet=False)
        if status:
            raise SystemExit(f"compare_models: training {ck} failed (exit status {status})")
        evaluate_checkpoint(ck, config_file=args.config, data_dir=args.data_dir, starts="all", out=folder,
                            progress=True)
        tqdm.write(f"done: {folder}")
        sys.stdout.flush()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--models", default="tabular,features,residual")
    p.add_argument("--goals", default="arrival")
    p.add_argument("--set", action="append", default=[], help="KEY=VALUE passed on to the training (train.py's --set)")
    p.add_argument("--config", help="scenario file (default: the paper's scenario)")
    p.add_argument("--base-seed", type=int, default=768432)
    p.add_argument("--out", default="experiments/out/compare")
    p.add_argument("--data-dir", default="data")
    p.add_argument("--report-only", action="store_true")
    args = p.parse_args(argv)
    if not args.report_only:
        run(args)
    print(report(args))
    return 0


def report(args) -> str:
    lines = []
    mean = lambda xs: sum(xs) / len(xs) if xs else float("nan")  # noqa: E731
    for model in args.models.split(","):
        for goal in args.goals.split(","):
            files = sorted(glob.glob(os.path.join(args.out, f"{model}-{goal}-s*", "results.json")))
            if not files:
                continue
            res = [json.load(open(f)) for f in files]
            types = sorted({s["type"] for s in res[0]["summary"]})
            schemes = [s for s in ("adapted", "meta", "scratch", "identifiable", "oracle", "driver-only")
                       if any(x["scheme"] == s for x in res[0]["summary"])]
            lines += ["", f"**{model} model, {goal}, all {res[0]['summary'][0]['episodes']} start states, "
                      f"{len(res)} seeds** (success rate / mean accumulated reward / mean regret against the oracle; "
                      "mean over seeds)", "",
                      "| type | " + " | ".join(schemes) + " | adapted = oracle on reaching | held-out CE adapted / "
                      "meta / oracle |",
                      "| --- |" + " --- |" * (len(schemes) + 2)]
            for t in types + ["all"]:
                cells = []
                for sch in schemes:
                    rows = [x for r in res for x in r["summary"] if x["scheme"] == sch and (t == "all" or x["type"] == t)]
                    regret = mean([x["mean_regret"] for x in rows if x["mean_regret"] is not None])
                    cells.append(f"{mean([x['success_rate'] for x in rows]):.2f} / {mean([x['mean_reward'] for x in rows]):.1f}"
                                 f" / {regret:.2f}")
                agree = []
                for r in res:
                    eps = {(e["type"], tuple(e["start"]), e["scheme"]): e["reached"] for e in r["episodes"]}
                    agree += [eps[(ty, st, "adapted")] == eps[(ty, st, "oracle")] for (ty, st, sch) in eps
                              if sch == "oracle" and (t == "all" or ty == t) and (ty, st, "adapted") in eps]
                ce = {s: mean([v[s] for r in res for ty, v in r.get("held_out_cross_entropy", {}).items()
                               if s in v and (t == "all" or int(ty) == t)]) for s in ("adapted", "meta", "oracle")}
                lines.append(f"| {t} | " + " | ".join(cells) + f" | {mean(agree):.2f} | "
                             + " / ".join(f"{ce[s]:.3f}" for s in ("adapted", "meta", "oracle")) + " |")
            lines += ["", per_driver(res, types)]
    return "\n".join(lines)


def per_driver(res, types) -> str:
    """Per driver: mean regret of adapted and meta with the standard error over seeds, whether
    adaptation hurts beyond that noise (adapted > meta + 2 s.e. of the paired difference), the
    identifiable reference, and for drivers with coefficients the effective coefficient error."""
    import statistics

    import torch

    from torchstack.learn.features import effective_coefficients

    def regret(r, t, scheme):
        return next(x["mean_regret"] for x in r["summary"] if x["type"] == t and x["scheme"] == scheme)

    def se(xs):
        return statistics.stdev(xs) / len(xs) ** 0.5 if len(xs) > 1 else float("nan")

    out = ["| driver | adapted regret | meta regret | adapted - meta (s.e.) | hurts beyond noise | identifiable "
           "| coefficient error adapted / meta |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for t in types:
        a = [regret(r, t, "adapted") for r in res]
        m = [regret(r, t, "meta") for r in res]
        ident = [regret(r, t, "identifiable") for r in res if any(x["scheme"] == "identifiable" for x in r["summary"])]
        d = [x - y for x, y in zip(a, m)]
        hurts = statistics.mean(d) > 2 * se(d) if len(d) > 1 else statistics.mean(d) > 0
        err = "-"
        true = res[0]["config"]["driver_types"][t - 1]
        if "c1" in true and all(str(t) in r["coefficients"] for r in res):
            w = torch.tensor([*true["c1"], *true["c2"], true["c4"]], dtype=torch.float64)
            e = {s: statistics.mean(float((effective_coefficients(torch.tensor(r["coefficients"][str(t)][s]))
                                           - effective_coefficients(w)).norm()) for r in res)
                 for s in ("adapted", "meta")}
            err = f"{e['adapted']:.2f} / {e['meta']:.2f}"
        out.append(f"| {t} | {statistics.mean(a):.2f} | {statistics.mean(m):.2f} | {statistics.mean(d):+.2f} ({se(d):.2f}) "
                   f"| {'**yes**' if hurts else 'no'} | {statistics.mean(ident):.2f} | {err} |" if ident else
                   f"| {t} | {statistics.mean(a):.2f} | {statistics.mean(m):.2f} | {statistics.mean(d):+.2f} ({se(d):.2f}) "
                   f"| {'**yes**' if hurts else 'no'} | - | {err} |")
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
