#!/usr/bin/env python3
"""Reproduce the paper's evaluation from a meta checkpoint (SPEC 8-9, paper Sec. 5).

``python evaluate.py --ckpt checkpoints/meta.pt`` adapts the meta utility to each driver type, drives each
type by receding horizon under every scheme of the world (adapted, meta, driver-only, oracle, scratch, ...),
runs the paper's forced-deviation cases, and writes results.json, results.md and figures to --out. Under
``adapt.plan_choice = "guarded"`` (the default) the adapted scheme announces, of the plans of the models
between the meta and the adapted one, the one the adapted model expects most of (results.json:
``plan_choice``); ``--set adapt.plan_choice=adapted`` plans with the adapted model always.
"""
import os

import torch

from torchstack.cli import (
    Parser,
    add_common_args,
    add_world_arg,
    device_of,
    load_meta_checkpoint,
    parse_type,
    run_main,
    set_threads,
)
from torchstack.drive.planning import DRIVERS, SCHEMES


def parse_args(argv=None):
    p = Parser(prog="evaluate.py", description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", required=True, help="meta checkpoint written by train.py")
    p.add_argument("--types", help="driver types, e.g. 3,5 (default: every type of the checkpoint's scenario)")
    p.add_argument("--schemes",
                   help=f"comma list of {', '.join(SCHEMES)}, or online (learning from her drives, SPEC 12; "
                                     "with --drives); with --sim highway also idm (highway-env's own IDM/MOBIL car, no "
                                     "assistant); default: every scheme the world drives")
    p.add_argument("--starts",
                   help="'paper' (each type's start: in the paper, or her 'start' in the config; the default), 'all' "
                        "(every state off the obstacles and the goal; the default with --drives) or a list like "
                        "'0,1,0;2,2,0'")
    p.add_argument("--drives", type=int,
                   help="per type, one driver drives D times in a row, each drive from a start drawn (seeded) from "
                        "--starts, under every scheme (default 20 with --schemes online)")
    p.add_argument("--logdir", help="--drives: TensorBoard folder for the regret and coefficients per drive")
    p.add_argument("--driver", choices=DRIVERS, default="argmax",
                   help="how the simulated driver answers: her quantal response's first maximum (argmax) or a draw "
                        "(sample); or a driver who does not do what the model predicts (SPEC 19): asleep (keep), "
                        "random, "
                        "noisy (her response at lam/10), late (to the previous announcement), worst (of her likely "
                        "answers)")
    p.add_argument("--episodes", type=int, default=1, help="episodes per case with a driver who draws (sample, random, "
                                                           "noisy; default 1)")
    p.add_argument("--seed", type=int, help="seed of adaptation and sampling (default: the checkpoint's)")
    p.add_argument("--out", default="results", help="output folder (default results/)")
    p.add_argument("--sweep", action="store_true",
                   help="robustness sweep: force every other driver action once at every step of each baseline drive")
    add_world_arg(p, "where the drives run")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--offsets-from", metavar="CKPT",
                   help="tabular checkpoint only: take the unidentified per-(x, a) row means of the adapted, meta and "
                        "scratch utilities from this features checkpoint (adapted to each type alike; docs/results.md)")
    add_common_args(p, checkpoint_config=True)
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    torch.set_default_dtype(torch.float64)
    set_threads(args.threads)
    from torchstack.evaluation import evaluate_checkpoint
    from torchstack.game.distributed import from_environment, shutdown

    device = device_of(args.device)
    ck, config = load_meta_checkpoint(args.ckpt, args.config, args.set)
    n = config.scenario.num_types
    types = None if args.types is None else [parse_type(t, n) for t in args.types.split(",") if t.strip()]
    schemes = None if args.schemes is None else [s.strip() for s in args.schemes.split(",") if s.strip()]
    parallel = from_environment(device)  # torchrun: each DP stage's states are sharded (docs/performance.md)
    try:
        result = evaluate_checkpoint(args.ckpt, args.sim, args.config, args.set, types, schemes, args.starts,
                                     args.driver, args.episodes, args.drives, args.sweep, args.seed, args.data_dir,
                                     device, args.offsets_from, args.logdir, args.out, not args.no_figures,
                                     not args.no_progress, parallel)
    finally:
        shutdown(parallel)
    if parallel.is_writer:
        print(result.markdown().split("\n## Episodes")[0])
        print(f"results: {os.path.join(args.out, 'results.json')}, {os.path.join(args.out, 'results.md')}")
    return 0


if __name__ == "__main__":
    run_main("evaluate.py", main)
