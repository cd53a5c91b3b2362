#!/usr/bin/env python3
"""Her engagement learned or fixed (SPEC 17, issue 29): configs/attention.toml over seeds.

    python experiments/attention_study.py --seeds 0,1,2,3,4 --out experiments/out/attention_engagement
    python experiments/attention_study.py --seeds 0,1,2,3,4 --out experiments/out/attention_engagement --report
    python experiments/attention_study.py --seeds 0,1,2,3,4 --sweep 3,10,30,100   # adapt.engagement_alpha

For each seed s and each ``train.engagement`` (``fixed``: the planner assumes the scenario's sigma for
everyone; ``learned``: it learns s_t, meta and adapted), what ``train.py --config configs/attention.toml --seed s``
and ``evaluate.py --starts all`` do (adapted, meta, the oracle that knows her sigma, driver-only), through the
package's API (:func:`torchstack.runs.train_checkpoint`, :func:`torchstack.evaluation.evaluate_checkpoint`).
The report prints, per type, success and regret (mean per drive against that oracle, +- s.e. over seeds), and the
adapted s_t beside her sigma (mean over seeds, and the largest distance |s_t - sigma_t| of any seed).
Each run trains and evaluates in this process; finished runs are skipped, so the study resumes.

``--online D``: for each seed's checkpoints, D online drives in a row per type (``evaluate.py --schemes
online,meta --drives D``, SPEC 12: the assistant learns from her answers at every step; with the learned
engagement it adapts s_0 with w, the stage her rows answer); the report prints success and regret per drive
(against the oracle that knows her sigma) of the online and the meta drives, and s_0 after the last drive.

``--sweep A1,A2,...``: for each seed's ``learned`` checkpoint and each type, Alg. 3 with
``adapt.engagement_alpha`` = A (everything else the defaults): the largest |s_t - sigma_t| over the stages,
and the held-out cross-entropy of her trees (``sweep.json``); what the default is chosen from.
"""
import argparse
import json
import math
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)  # this checkout's package, as the commands it ran before (PYTHONPATH=ROOT)
MODES = ("fixed", "learned")
SCHEMES = ("adapted", "meta", "oracle", "driver-only")
NAMES = {1: "attentive (every stage)", 2: "the paper's sigma", 3: "distracted (once)"}


def _train(ckpt: str, seed: int, mode: str, out: str) -> None:
    """``train.py --config configs/attention.toml --set train.engagement=MODE --seed S`` into ``ckpt``."""
    from torchstack.runs import run_config, train_checkpoint
    config = run_config(os.path.join(ROOT, "configs", "attention.toml"), [f"train.engagement={mode}"], seed=seed)
    status = train_checkpoint(config, ckpt, logdir=os.path.join(out, "runs"), data_dir=os.path.join(out, "data"))
    if status:
        raise SystemExit(f"attention_study: training {ckpt} failed (exit status {status})")


def _evaluate(ckpt: str, out: str, folder: str, **options) -> None:
    """``evaluate.py --ckpt CKPT --data-dir OUT/data --out FOLDER`` with ``options`` (its figures too)."""
    from torchstack.evaluation import evaluate_checkpoint
    evaluate_checkpoint(ckpt, data_dir=os.path.join(out, "data"), out=folder, figures=True, **options)


def one(seed: int, mode: str, out: str, train_only: bool = False) -> None:
    folder = os.path.join(out, f"{mode}-s{seed}")
    if os.path.isfile(os.path.join(folder, "results.json")):
        return
    ckpt = os.path.join(out, f"{mode}-s{seed}.pt")
    if not os.path.isfile(ckpt):
        _train(ckpt, seed, mode, out)
    if train_only:
        return
    from tqdm import tqdm

    from torchstack.config import (
        AdaptConfig,  # today's default step on s_t (a checkpoint keeps the one it was made with)
    )
    _evaluate(ckpt, out, folder, starts="all", schemes=list(SCHEMES),
              overrides=[f"adapt.engagement_alpha={AdaptConfig().engagement_alpha:g}"])
    tqdm.write(f"{mode} seed {seed}: done")
    sys.stdout.flush()


def online(seed: int, mode: str, out: str, drives: int) -> None:
    """``drives`` online drives in a row per type from the seed's checkpoint (``{mode}-s{seed}-online{drives}``)."""
    folder = os.path.join(out, f"{mode}-s{seed}-online{drives}")
    if os.path.isfile(os.path.join(folder, "results.json")):
        return
    one(seed, mode, out, train_only=True)
    from tqdm import tqdm
    _evaluate(os.path.join(out, f"{mode}-s{seed}.pt"), out, folder, schemes=["online", "meta"], drives=drives,
              seed=seed)
    tqdm.write(f"{mode} seed {seed}: {drives} online drives per type done")
    sys.stdout.flush()


def report_online(seeds, out, drives) -> str:
    """Per driver and engagement mode: online and meta drives' success / mean regret (+- s.e. over seeds), and
    the online model's s_0 after the last drive (mean over seeds, range)."""
    rows, s0 = {}, {}
    for mode, d in _results(seeds, out, f"-online{drives}", rows):
        last = {}
        for e in d["episodes"]:
            if mode == "learned" and e["scheme"] == "online" and e["drive"] >= last.get(e["type"], (0,))[0]:
                last[e["type"]] = (e["drive"], e["engagement"][0])
        for k, (_, v) in last.items():
            s0.setdefault(k, []).append(v)
    lines = [f"seeds: {', '.join(map(str, seeds))}; {drives} online drives in a row per type; success / mean regret "
             "per drive against the oracle that knows her sigma (+- s.e. over seeds)", "",
             "| driver | engagement | online | meta | online s_0 after the last drive (range) |",
             "| --- | --- | --- | --- | --- |"]
    for k in sorted({k for _, k, _ in rows}):
        for mode in MODES:
            v = s0.get(k, []) if mode == "learned" else []
            cells = _cells(rows, mode, k, ("online", "meta"))
            cells.append(f"{sum(v) / len(v):.2f} ({min(v):.2f}..{max(v):.2f})" if v else "-")
            lines.append(f"| {NAMES.get(k, k)} | {mode} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _results(seeds, out, suffix, rows):
    """``(mode, results.json)`` of every finished run ``{mode}-s{seed}{suffix}``; each summary row's success and
    mean regret added to ``rows[(mode, type, scheme)]``."""
    for mode in MODES:
        for s in seeds:
            path = os.path.join(out, f"{mode}-s{s}{suffix}", "results.json")
            if not os.path.isfile(path):
                continue
            d = json.load(open(path))
            for r in d["summary"]:
                rows.setdefault((mode, r["type"], r["scheme"]), []).append((r["success_rate"], r["mean_regret"]))
            yield mode, d


def _cells(rows, mode, k, schemes) -> list:
    """``success % / regret ± s.e.`` over seeds of each scheme (``-`` where none ran)."""
    cells = []
    for scheme in schemes:
        got = rows.get((mode, k, scheme), [])
        if not got:
            cells.append("-")
            continue
        (sm, _), (rm, rse) = mean_se([g[0] for g in got]), mean_se([g[1] for g in got])
        cells.append(f"{100 * sm:.1f} % / {rm:.3f} ± {rse:.3f}")
    return cells


def sweep(seeds, alphas, out) -> str:
    import dataclasses

    import torch

    from torchstack.checkpoint import load_checkpoint
    from torchstack.game.scenario import build_tables
    from torchstack.learn.adaptation import adapt_parameters
    from torchstack.learn.meta import predictive_loss
    from torchstack.learn.models import model_of
    from torchstack.training import held_out, load_or_generate_data, training_pool
    path = os.path.join(out, "sweep.json")
    done = json.load(open(path)) if os.path.isfile(path) else {}
    for s in seeds:
        ck = load_checkpoint(os.path.join(out, f"learned-s{s}.pt"))
        cfg = ck["config"]
        tables = build_tables(cfg.scenario)
        records, _, _ = load_or_generate_data(cfg, tables, os.path.join(out, "data"))
        pool, kept = training_pool(cfg, records), held_out(cfg, records)
        model = model_of(cfg, tables)
        for a in alphas:
            for k in range(cfg.scenario.num_types):
                key = f"{s},{a:g},{k + 1}"
                if key in done:
                    continue
                ad = dataclasses.replace(cfg.adapt, engagement_alpha=a)
                p = adapt_parameters(model, ck["params"], pool.of_type(k), ad, torch.Generator().manual_seed(s))
                sig = cfg.scenario.driver_sigma(k)
                s_hat = model.engagement(p).tolist()
                ce = predictive_loss(tables, model.utility(p), kept.of_type(k), sigma=model.sigma(p))
                done[key] = {"s": s_hat, "sigma": list(sig), "error": max(abs(x - y) for x, y in zip(s_hat, sig)),
                             "held_out_ce": ce}
                with open(path + ".part", "w") as f:
                    json.dump(done, f)
                os.replace(path + ".part", path)
    lines = ["| adapt.engagement_alpha | largest abs(s_t - sigma_t), mean over seeds (worst seed), per type | "
             "held-out cross-entropy, mean per type |", "| --- | --- | --- |"]
    for a in alphas:
        errs, ces = [], []
        for k in (1, 2, 3):
            got = [done[f"{s},{a:g},{k}"] for s in seeds if f"{s},{a:g},{k}" in done]
            errs.append(f"{sum(g['error'] for g in got) / len(got):.3f} ({max(g['error'] for g in got):.3f})")
            ces.append(f"{sum(g['held_out_ce'] for g in got) / len(got):.4f}")
        lines.append(f"| {a:g} | " + ", ".join(errs) + " | " + ", ".join(ces) + " |")
    return "\n".join(lines)


def mean_se(xs):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    if not xs:
        return float("nan"), float("nan")
    m = sum(xs) / len(xs)
    se = math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1) / len(xs)) if len(xs) > 1 else 0.0
    return m, se


def report(seeds, out) -> str:
    rows = {}
    engagement = {}
    for _, d in _results(seeds, out, "", rows):
        for k, c in d.get("coefficients", {}).items():
            if "engagement" in c:
                engagement.setdefault(int(k), []).append(c["engagement"])
    names = NAMES
    lines = [f"seeds: {', '.join(map(str, seeds))}; success / mean regret per drive against the oracle that knows "
             "her sigma (+- s.e. over seeds)", "",
             "| driver | engagement | adapted | meta | driver-only |", "| --- | --- | --- | --- | --- |"]
    for k in sorted({k for _, k, _ in rows}):
        for mode in MODES:
            cells = _cells(rows, mode, k, ("adapted", "meta", "driver-only"))
            lines.append(f"| {names.get(k, k)} | {mode} | " + " | ".join(cells) + " |")
    if engagement:
        lines += ["",
                  "Adapted s_t beside her sigma (mean over seeds; in brackets the largest |s_t - sigma_t| of any seed); "
                  "the meta s_t:", "", "| driver | sigma | adapted s_t | meta s_t |", "| --- | --- | --- | --- |"]
        for k, runs in sorted(engagement.items()):
            T = len(runs[0]["sigma"])
            sig = runs[0]["sigma"]
            ad = [sum(r["adapted"][t] for r in runs) / len(runs) for t in range(T)]
            worst = [max(abs(r["adapted"][t] - sig[t]) for r in runs) for t in range(T)]
            me = [sum(r["meta"][t] for r in runs) / len(runs) for t in range(T)]
            lines.append(f"| {names.get(k, k)} | {' '.join(map(str, sig))} | "
                         + " ".join(f"{a:.2f} ({w:.2f})" for a, w in zip(ad, worst)) + " | "
                         + " ".join(f"{m:.2f}" for m in me) + " |")
    return "\n".join(lines)


def figure(seeds, out, path) -> None:
    """Adapted s_t against her sigma_t per type (mean over seeds, bars the range), and the meta s_t."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    runs = {}
    for s in seeds:
        p = os.path.join(out, f"learned-s{s}", "results.json")
        if os.path.isfile(p):
            for k, c in json.load(open(p)).get("coefficients", {}).items():
                runs.setdefault(int(k), []).append(c["engagement"])
    names = {1: "attentive (every stage)", 2: "the paper's sigma", 3: "distracted (once)"}
    fig, axes = plt.subplots(1, len(runs), figsize=(4 * len(runs), 3.2), sharey=True)
    for ax, (k, rs) in zip(axes, sorted(runs.items())):
        T = len(rs[0]["sigma"])
        t = list(range(T))
        ad = [[r["adapted"][i] for r in rs] for i in t]
        mean = [sum(a) / len(a) for a in ad]
        ax.bar([i - 0.2 for i in t], rs[0]["sigma"], width=0.4, color="#bbbbbb", label="her sigma")
        ax.bar([i + 0.2 for i in t], mean, width=0.4, color="#3060c0", label="adapted s_t",
               yerr=[[m - min(a) for m, a in zip(mean, ad)], [max(a) - m for m, a in zip(mean, ad)]], capsize=3)
        ax.plot(t, [sum(r["meta"][i] for r in rs) / len(rs) for i in t], "k.--", label="meta s_t")
        ax.set_title(names.get(k, str(k)), fontsize=10)
        ax.set_xticks(t)
        ax.set_xlabel("stage t")
    axes[0].set_ylabel("probability she decides")
    axes[0].legend(fontsize=8, loc="center left")
    fig.suptitle(f"configs/attention.toml: her engagement learned from her trees ({len(seeds)} seeds)", fontsize=10)
    fig.tight_layout()
    tmp = path + ".part.png"
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    print(f"figure: {path}")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="0,1,2,3,4")
    p.add_argument("--modes", default=",".join(MODES))
    p.add_argument("--out", default=os.path.join(ROOT, "experiments", "out", "attention_engagement"))
    p.add_argument("--report", action="store_true", help="only print the table of the finished runs")
    p.add_argument("--sweep", help="adapt.engagement_alpha values to compare on the learned checkpoints")
    p.add_argument("--train-only", action="store_true", help="only train the checkpoints (no evaluate.py)")
    p.add_argument("--figure", help="with --report: also draw the adapted s_t against sigma to this PNG")
    p.add_argument("--online", type=int, help="D online drives in a row per type from each checkpoint")
    args = p.parse_args()
    import torch
    from tqdm import tqdm
    torch.set_default_dtype(torch.float64)  # as the package's commands compute (training, evaluation, the sweep)
    seeds = [int(s) for s in args.seeds.split(",")]
    runs = [(s, mode) for s in seeds for mode in args.modes.split(",")]
    os.makedirs(args.out, exist_ok=True)
    if args.online:
        for s, mode in tqdm(runs if not args.report else [], desc="attention_study online", unit="run"):
            online(s, mode, args.out, args.online)
        print(report_online(seeds, args.out, args.online))
        return
    if args.sweep:
        for s in tqdm(seeds, desc="attention_study training", unit="run"):
            one(s, "learned", args.out, train_only=True)
        print(sweep(seeds, [float(a) for a in args.sweep.split(",")], args.out))
        return
    if not args.report:
        for s, mode in tqdm(runs, desc="attention_study", unit="run"):
            one(s, mode, args.out, args.train_only)
    print(report(seeds, args.out))
    if args.figure:
        figure(seeds, args.out, args.figure)


if __name__ == "__main__":
    main()
