#!/usr/bin/env python3
"""Meta-train the paper's setting with several seeds and plot the learning curves (paper Fig. 2a).

    python experiments/train_seeds.py --seeds 10 --out experiments/out            # second order
    python experiments/train_seeds.py --seeds 5 --first-order --out experiments/out
    python experiments/train_seeds.py --plot-only --out experiments/out           # figure from saved runs

Each seed s trains with scenario seed 768432 + s (data, initial utility and sampling all change)
and writes ``seed{s}.pt`` (``seed{s}-fo.pt`` first order); the figure shows mean and spread over
seeds of the test loss, overall and at [0,0,0] and [0,2,0].
"""
import argparse
import glob
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402


def run_seed(s, args):
    from torchstack.config import load_config
    from torchstack.game.scenario import build_tables
    from torchstack.training import fresh_state, load_or_generate_data, train
    over = [f"seed={768432 + s}",
            f"train.iterations={args.iters}"] + (["train.first_order=true"] if args.first_order else [])
    paper = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs", "paper.toml")
    config = load_config(paper, over + list(args.set))  # Fig. 2a: the paper's setting (tabular, terminal)
    tables = build_tables(config.scenario)
    records, _, _ = load_or_generate_data(config, tables, args.data_dir)
    path = os.path.join(args.out, f"seed{s}{'-fo' if args.first_order else ''}.pt")
    if os.path.isfile(path) and torch.load(path, weights_only=True)["iteration"] >= args.iters:
        print(f"seed {s}: {path} exists, skipped", flush=True)
        return
    t0 = time.time()
    state = train(config, tables, records, fresh_state(config, tables), path, progress=False)
    h = state.history
    print(f"seed {s}{' (first order)' if args.first_order else ''}: {time.time() - t0:.0f} s, loss "
          f"{np.mean([r['loss'] for r in h[:10]]):.3f} -> {np.mean([r['loss'] for r in h[-10:]]):.3f}", flush=True)
    with open(path.replace(".pt", ".time.json"), "w") as f:
        json.dump({"seconds": time.time() - t0, "iterations": args.iters}, f)


def smooth(x, w):
    x = np.asarray(x, dtype=float)
    out = np.full_like(x, np.nan)
    for i in range(len(x)):
        seg = x[max(0, i - w + 1): i + 1]
        seg = seg[np.isfinite(seg)]
        out[i] = seg.mean() if seg.size else np.nan
    return out


def plot(args):
    from torchstack.plots import save_curves_figure
    for suffix, name in (("", "second order"), ("-fo", "first order")):
        files = sorted(f for f in glob.glob(os.path.join(args.out, f"seed*{suffix}.pt"))
                       if (suffix == "-fo") == f.endswith("-fo.pt"))
        if not files:
            continue
        hs = [torch.load(f, weights_only=True)["history"] for f in files]
        n = min(len(h) for h in hs)
        curves = {}
        for key, label in (("loss", "overall"), ("loss_0_0_0", "x = [0,0,0]"), ("loss_0_2_0", "x = [0,2,0]")):
            curves[label] = np.stack([smooth([r[key] for r in h[:n]], args.smooth) for h in hs])
        fig = os.path.join(args.out, f"fig2a_learning_curves{suffix}.png")
        save_curves_figure(fig, curves, ylabel=f"test loss (moving mean of {args.smooth})",
                           title=f"meta-learning, {name}, {len(files)} seeds")
        summary = {label: {"first_100_mean": float(np.nanmean(c[:, :100])), "last_100_mean": float(np.nanmean(c[:, -100:])),
                           "first_100_spread": float(np.nanstd(np.nanmean(c[:, :100], 1))),
                           "last_100_spread": float(np.nanstd(np.nanmean(c[:, -100:], 1)))}
                   for label, c in curves.items()}
        with open(fig.replace(".png", ".json"), "w") as f:
            json.dump({"seeds": len(files), "iterations": n, "curves": summary}, f, indent=1)
        print(f"{name}: {len(files)} seeds -> {fig}")
        for label, s in summary.items():
            print(f"  {label:<12} first 100 it: {s['first_100_mean']:.3f} (spread {s['first_100_spread']:.3f})  "
                  f"last 100 it: {s['last_100_mean']:.3f} (spread {s['last_100_spread']:.3f})")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--iters", type=int, default=1500)
    p.add_argument("--first-order", action="store_true")
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--out", default="experiments/out")
    p.add_argument("--data-dir", default="data")
    p.add_argument("--smooth", type=int, default=25)
    p.add_argument("--plot-only", action="store_true")
    args = p.parse_args()
    torch.set_default_dtype(torch.float64)
    os.makedirs(args.out, exist_ok=True)
    if not args.plot_only:
        for s in range(args.first_seed, args.first_seed + args.seeds):
            run_seed(s, args)
    plot(args)


if __name__ == "__main__":
    main()
