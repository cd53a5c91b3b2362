#!/usr/bin/env python3
"""Meta-train the driver's utility (paper Alg. 1-2): ``python train.py``.

Generates (or reloads) the decision trees, runs successive meta-learning with the MAML step
on composite utilities, logs the losses to TensorBoard and writes a checkpoint of the meta
utility for ``adapt.py`` and ``evaluate.py``.
"""
import json
import os
import sys
import time

import torch

from torchstack.cli import Parser, UsageError, add_common_args, device_of, run_main, writable_dir, writable_file
from torchstack.config import load_config


def parse_args(argv=None):
    p = Parser(prog="train.py", description=__doc__.splitlines()[0])
    p.add_argument("--iters", type=int, help="meta iterations (default: train.iterations = 1500 for the tabular "
                                             "model, train.features_iterations = 300 for the features model)")
    p.add_argument("--seed", type=int, help="random seed of data, initial utility and sampling (default 768432)")
    p.add_argument("--first-order", action="store_true", help="first-order MAML (drop the Hessian term)")
    p.add_argument("--logdir", default="runs", help="TensorBoard folder; each run gets a subfolder (default runs/)")
    p.add_argument("--ckpt", default="checkpoints/meta.pt", help="checkpoint to write (default checkpoints/meta.pt)")
    p.add_argument("--resume", metavar="CKPT", help="continue the run saved in this checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_common_args(p, checkpoint_config=False)
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    torch.set_default_dtype(torch.float64)
    from torchstack.checkpoint import load_checkpoint
    from torchstack.scenario import build_tables
    from torchstack.training import (
        Interrupted,
        NonFiniteError,
        fresh_state,
        load_or_generate_data,
        state_from_checkpoint,
        train,
    )

    device = device_of(args.device)
    overrides = list(args.set)
    if args.iters is not None and args.iters < 1:
        raise UsageError(f"--iters {args.iters}: expected a positive number of iterations")
    if args.seed is not None:
        if args.seed < 0:
            raise UsageError(f"--seed {args.seed}: expected a non-negative integer")
        overrides.append(f"seed={args.seed}")
    if args.first_order:
        overrides.append("train.first_order=true")
    resume = None
    if args.resume:
        resume = load_checkpoint(args.resume, kind="meta")
        if args.config or args.set or args.seed is not None or args.first_order:
            given = load_config(args.config, args.set + ([f"seed={args.seed}"] if args.seed is not None else [])
                                + (["train.first_order=true"] if args.first_order else []))
            if {k: v for k, v in given.to_dict().items() if k != "train"} != \
                    {k: v for k, v in resume["config"].to_dict().items() if k != "train"} or \
                    given.train.first_order != resume["config"].train.first_order or \
                    given.train.model != resume["model"]:
                raise UsageError(f"--resume {args.resume}: the config given differs from the checkpoint's "
                                 f"({resume['model']} model); resume without --config/--set/--seed/--first-order")
        config = resume["config"]
        if args.ckpt == "checkpoints/meta.pt":
            args.ckpt = args.resume
    else:
        config = load_config(args.config, overrides)
    if args.iters is not None:  # the iteration count of the model being trained
        from dataclasses import replace
        key = "features_iterations" if config.train.model == "features" else "iterations"
        config = replace(config, train=replace(config.train, **{key: args.iters}))
    writable_file(args.ckpt, "checkpoint")
    writable_dir(args.logdir, "log folder")
    writable_dir(args.data_dir, "data folder")

    tables = build_tables(config.scenario)
    records, data_file, reloaded = load_or_generate_data(config, tables, args.data_dir)
    print(f"data: {'reloaded' if reloaded else 'generated'} {len(records)} rows "
          f"({config.train.trees_per_type} trees x {config.scenario.num_types} types) in {data_file}")
    tables = tables.to(device)
    records = records.to(device)
    if resume is not None:
        state = state_from_checkpoint(resume, device)
        from torchstack.models import model_of
        total = model_of(config, tables).steps(config.train)[2]
        print(f"resuming {args.resume} at iteration {state.iteration} of {total}")
    else:
        state = fresh_state(config, tables)
        state.params = state.params.to(device)

    from torch.utils.tensorboard import SummaryWriter
    run_name = (time.strftime("%Y%m%d-%H%M%S") + f"-seed{config.scenario.seed}"
                + ("-features" if config.train.model == "features" else "")
                + ("-fo" if config.train.first_order else "") + ("-arrival" if config.scenario.goal_reward == "arrival" else ""))
    run_dir = os.path.join(args.logdir, run_name)
    n = 1
    while os.path.exists(run_dir):  # two runs started in the same second keep separate logs
        n += 1
        run_dir = os.path.join(args.logdir, f"{run_name}-{n}")
    writer = SummaryWriter(run_dir)
    writer.add_text("config", "```\n" + json.dumps(config.to_dict(), indent=1) + "\n```")
    writer.add_text("seed", str(config.scenario.seed))
    t0 = time.time()
    try:
        state = train(config, tables, records, state, args.ckpt, writer, progress=not args.no_progress)
    except Interrupted as e:
        writer.close()
        print(f"train.py: {e}; resume with: python train.py --resume {args.ckpt}", file=sys.stderr)
        return 130
    except NonFiniteError as e:
        writer.close()
        print(f"train.py: error: {e}; training stopped, the last good checkpoint (if any) is kept at {args.ckpt}",
              file=sys.stderr)
        return 1
    writer.close()
    h = state.history
    first = sum(r["loss"] for r in h[:10]) / max(len(h[:10]), 1)
    last = sum(r["loss"] for r in h[-10:]) / max(len(h[-10:]), 1)
    print(f"done: {state.iteration} iterations in {time.time() - t0:.1f} s; test loss {first:.3f} (first 10) -> "
          f"{last:.3f} (last 10)")
    if config.train.model == "features":
        from torchstack.scenario import COEFFICIENTS
        print("meta coefficients: " + ", ".join(f"{n} = {v:.3f}" for n, v in zip(COEFFICIENTS, state.params.tolist())))
    print(f"checkpoint: {args.ckpt}")
    print(f"logs: {run_dir}  (tensorboard --logdir {args.logdir})")
    return 0


if __name__ == "__main__":
    run_main("train.py", main)
