#!/usr/bin/env python3
"""A shield on every answer (SPEC 19, issue 42): what it costs to make every one of her answers safe, not only keep.

The package's shield (``plan.shield = "keep"``) restricts the leader to A_safe(x), the actions after which her keep
stays in the keep-viable set V. This probe restricts him further, to the actions after which each of her six answers
b has a move (x, a, b) that does not crash and ends in V (stop, after which every answer stands still, is always
one on a still road), keeping A_safe where no action is that safe. It swaps the road's shield for that mask (the one
place the shield's mask is made, ``torchstack.game.layouts.keep_viable``) and evaluates the default checkpoint of
``--seed`` on the paper's road from every free start, for the drivers named, beside the keep shield:

    OMP_NUM_THREADS=1 python experiments/answers_shield_probe.py --out experiments/out/answers_shield

Measured (docs/results.md, "Safety"): no driver crashes under it, the random one included, but the plans stall.
"""
import argparse
import json
import os
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)

BASE_SEED = 768432


def every_answer(keep_viable):
    """``keep_viable`` with its masks restricted to the actions after which every answer stays in V."""
    import torch

    from torchstack.game.safety import KeepViable
    from torchstack.game.scenario import next_state_table

    def shield(config, next_state=None, past_end=True, arrival_goal=None):
        kv = keep_viable(config, next_state, past_end, arrival_goal)
        ns = next_state_table(config) if next_state is None else next_state
        K, rows = kv.static_step, []
        for k in range(K + 1):
            ok = (~kv.crash[k] & kv.viable[min(k + 1, K)][ns]).all(-1) & kv.keep_safe[k]
            if arrival_goal is not None:
                ok = ok | arrival_goal.unsqueeze(-1)
            rows.append(torch.where(ok.any(-1, keepdim=True), ok, kv.allowed[k]))
        return KeepViable(kv.viable, kv.keep_safe, torch.stack(rows), kv.crash, kv.free)
    return shield


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0, help="the checkpoint's seed (768432 + SEED)")
    p.add_argument("--drivers", default="argmax,random,late,asleep")
    p.add_argument("--out", default=os.path.join(ROOT, "experiments", "out", "answers_shield"))
    args = p.parse_args(argv)
    import torch

    import torchstack.game.layouts as layouts
    from torchstack.evaluation import evaluate_checkpoint
    from torchstack.runs import run_config, train_checkpoint
    torch.set_num_threads(1)
    ck = os.path.join(args.out, f"paper-s{args.seed}.pt")
    if not os.path.exists(ck):
        os.makedirs(args.out, exist_ok=True)
        if train_checkpoint(run_config(None, seed=BASE_SEED + args.seed), ck + ".partial.pt",
                            logdir=os.path.join(args.out, "runs"), data_dir=os.path.join(args.out, "data"),
                            progress=False):
            raise SystemExit("answers_shield_probe: training failed")
        os.replace(ck + ".partial.pt", ck)
    keep = layouts.keep_viable
    print("| shield | driver | scheme | drives | crashed | reached |\n| --- | --- | --- | --- | --- | --- |")
    for name, make in (("keep", keep), ("every answer", every_answer(keep))):
        layouts.keep_viable = make
        for driver in args.drivers.split(","):
            out = os.path.join(args.out, name.replace(" ", "_"), driver)
            evaluate_checkpoint(ck, schemes=["adapted", "meta", "oracle"], starts="all", driver=driver, episodes=1,
                                seed=BASE_SEED + args.seed, data_dir=os.path.join(args.out, "data"), out=out)
            with open(os.path.join(out, "results.json")) as f:
                eps = json.load(f)["episodes"]
            for scheme in ("adapted", "meta", "oracle"):
                e = [x for x in eps if x["scheme"] == scheme]
                print(f"| {name} | {driver} | {scheme} | {len(e)} | {sum(x['crashed'] for x in e)} | "
                      f"{sum(x['reached'] for x in e)} |", flush=True)
    layouts.keep_viable = keep


if __name__ == "__main__":
    main()
