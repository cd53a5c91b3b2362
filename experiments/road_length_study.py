#!/usr/bin/env python3
"""Meta-learning on roads of other sizes (issue 17, item 5): loss curves over seeds, adapted fit.

The four-lane scenario (``configs/four_lanes.toml``) lengthened to P positions: the same lanes,
types, horizon and decision indicator, its four obstacles repeated every 12 positions, the goal at
the far end [P-1, 3, 0]. For each variant (a driver model and its options), road length and seed
it does what the package's own commands do, through its API (:func:`torchstack.runs.train_checkpoint`,
:func:`torchstack.evaluation.evaluate_checkpoint`)::

    python train.py --config OUT/four_lanes_P.toml --set train.model=M [--set ...] --seed S --ckpt ...
    python evaluate.py --ckpt ... --schemes adapted,oracle --starts paper --no-figures --out ...

(a run whose results.json exists is not repeated), then prints per variant and length: how many
seeds end with a lower test loss (mean of the last 50 iterations below the first 50), the means
of the first and last 50, the largest adapted coefficient, and per type the held-out
cross-entropy of the adapted model over that of her true utility (worst seed). ``--figure``
draws the loss curves (mean and range over seeds) per length and variant.

    python experiments/road_length_study.py --seeds 5 --figure docs/figures/road_length_loss.png
"""
import argparse
import glob
import json
import os
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)

VARIANTS = {
    "residual": ["train.model=residual"],
    "features": ["train.model=features"],
    "features-no-trust-region": ["train.model=features", "train.trust_region=0"],
}
"""Each variant's config overrides (``KEY=VALUE``, train.py's ``--set``)."""


def road_config(P: int) -> str:
    """The four-lane scenario lengthened to P positions, as TOML text."""
    import tomllib
    with open(os.path.join(ROOT, "configs", "four_lanes.toml"), "rb") as f:
        base = tomllib.load(f)
    obstacles = sorted({(p + 12 * k, y) for k in range(P // 12 + 1) for p,
                        y in base["obstacles"] if p + 12 * k < P - 1})
    lines = [f"positions = {P}", f"lanes = {base['lanes']}", f"velocities = {base['velocities']}",
             f"obstacles = {[list(o) for o in obstacles]}", f"goal = [{P - 1}, {base['goal'][1]}, 0]",
             f"goal_reward = \"{base['goal_reward']}\"", f"horizon = {base['horizon']}", f"sigma = {base['sigma']}",
             f"type_probs = {base['type_probs']}"]
    for d in base["driver_types"]:
        lines += ["", "[[driver_types]]", f"name = \"{d['name']}\"", f"c1 = {d['c1']}", f"c2 = {d['c2']}",
                  f"c4 = {d['c4']}", f"start = {d['start']}"]
    return "\n".join(lines) + "\n"


def runs(args):
    for variant in args.variants.split(","):
        for P in map(int, args.lengths.split(",")):
            for s in range(args.seeds if variant != "features-no-trust-region" else min(args.seeds,
                                                                                        args.baseline_seeds)):
                yield variant, P, s, os.path.join(args.out, f"{variant}-P{P}-s{s}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--baseline-seeds", type=int, default=3, help="seeds of features-no-trust-region")
    p.add_argument("--lengths", default="12,20,28,40")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--base-seed", type=int, default=768432)
    p.add_argument("--out", default="experiments/out/road_length")
    p.add_argument("--data-dir", default="data")
    p.add_argument("--figure", help="PNG of the loss curves")
    p.add_argument("--report-only", action="store_true")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    for P in map(int, args.lengths.split(",")):
        with open(os.path.join(args.out, f"four_lanes_{P}.toml"), "w") as f:
            f.write(road_config(P))
    if not args.report_only:
        run(args)
    print(report(args))
    return 0


def run(args):
    """Train and evaluate every run whose results.json is missing (a progress bar over them)."""
    import torch
    from tqdm import tqdm

    from torchstack.evaluation import evaluate_checkpoint
    from torchstack.runs import run_config, train_checkpoint
    torch.set_default_dtype(torch.float64)
    todo = [r for r in runs(args) if not os.path.isfile(os.path.join(r[3], "results.json"))]
    for variant, P, s, folder in tqdm(todo, desc="road_length_study", unit="run"):
        cfg = os.path.join(args.out, f"four_lanes_{P}.toml")
        ck = os.path.join(folder, "meta.pt")
        status = train_checkpoint(run_config(cfg, VARIANTS[variant], seed=args.base_seed + s), ck,
                                  logdir=os.path.join(folder, "runs"), data_dir=args.data_dir)
        if status:
            raise SystemExit(f"road_length_study: training {ck} failed (exit status {status})")
        evaluate_checkpoint(ck, config_file=cfg, data_dir=args.data_dir, schemes=["adapted", "oracle"],
                            starts="paper", out=folder, progress=True)
        tqdm.write(f"done: {folder}")
        sys.stdout.flush()


def _histories(args, variant, P):
    import torch
    out = []
    for f in sorted(glob.glob(os.path.join(args.out, f"{variant}-P{P}-s*", "meta.pt"))):
        out.append([r["loss"] for r in torch.load(f, weights_only=True)["history"]])
    return out


def report(args) -> str:
    mean = lambda xs: sum(xs) / len(xs) if xs else float("nan")  # noqa: E731
    lines = ["| variant | positions | seeds whose loss falls | loss first 50 -> last 50 (mean over seeds) | "
             "largest adapted coefficient | held-out CE adapted / true utility, per type (worst seed) | "
             "reached from her start, adapted / oracle (all seeds) |", "| --- | --- | --- | --- | --- | --- | --- |"]
    curves = {}
    for variant in args.variants.split(","):
        for P in map(int, args.lengths.split(",")):
            hist = _histories(args, variant, P)
            res = [json.load(open(f)) for f in sorted(glob.glob(os.path.join(args.out, f"{variant}-P{P}-s*",
                                                                             "results.json")))]
            if not hist or not res:
                continue
            curves[(variant, P)] = hist
            falls = sum(mean(h[-50:]) < mean(h[:50]) for h in hist)
            first, last = mean([mean(h[:50]) for h in hist]), mean([mean(h[-50:]) for h in hist])
            biggest = max(max(c["adapted"]) for r in res for c in r["coefficients"].values())
            types = sorted({int(t) for r in res for t in r["held_out_cross_entropy"]})
            ratio = [max(r["held_out_cross_entropy"][str(t)]["adapted"] / r["held_out_cross_entropy"][str(t)]["oracle"]
                         for r in res) for t in types]
            reached = {s: [e["reached"] for r in res for e in r["episodes"] if e["scheme"] == s]
                       for s in ("adapted", "oracle")}
            lines.append(f"| {variant} | {P} | {falls} of {len(hist)} | {first:.2f} -> {last:.2f} | {biggest:.2f} | "
                         + ", ".join(f"{x:.2f}" for x in ratio) + f" | {sum(reached['adapted'])} / "
                         f"{sum(reached['oracle'])} of {len(reached['adapted'])} |")
    if args.figure and curves:
        _figure(args.figure, curves, [int(x) for x in args.lengths.split(",")])
    return "\n".join(lines)


def _figure(path, curves, lengths):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    fig, axes = plt.subplots(1, len(lengths), figsize=(4 * len(lengths), 3.2), sharey=False)
    for ax, P in zip(np.atleast_1d(axes), lengths):
        for (variant, Q), hist in curves.items():
            if Q != P:
                continue
            n = min(map(len, hist))
            h = np.array([x[:n] for x in hist])
            k = 10
            smooth = np.array([np.convolve(row, np.ones(k) / k, mode="valid") for row in h])
            it = np.arange(smooth.shape[1]) + k
            line, = ax.plot(it, smooth.mean(0), label=f"{variant} ({len(hist)} seeds)")
            ax.fill_between(it, smooth.min(0), smooth.max(0), color=line.get_color(), alpha=0.2)
        ax.set_title(f"{P} positions")
        ax.set_xlabel("meta iteration")
        ax.set_yscale("log")
    np.atleast_1d(axes)[0].set_ylabel("test loss (10-iteration mean)")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
