#!/usr/bin/env python3
"""Meta-train the driver's utility (paper Alg. 1-2): ``python train.py``.

Generates (or reloads) the decision trees, runs successive meta-learning with the MAML step
on composite utilities, logs the losses to TensorBoard and writes a checkpoint of the meta
utility for ``adapt.py`` and ``evaluate.py``.
"""

import torch

from torchstack.cli import (
    Parser,
    UsageError,
    add_common_args,
    device_of,
    run_main,
    set_threads,
    writable_dir,
    writable_file,
)


def parse_args(argv=None):
    p = Parser(prog="train.py", description=__doc__.splitlines()[0])
    p.add_argument("--iters", type=int, help="meta iterations (default: train.features_iterations = 300 for the "
                                             "residual and features models, train.iterations = 1500 for the tabular "
                                             "model of configs/paper.toml)")
    p.add_argument("--seed", type=int, help="random seed of data, initial utility and sampling (default 768432)")
    p.add_argument("--first-order", action="store_true", help="first-order MAML (drop the Hessian term)")
    p.add_argument("--logdir", default="runs", help="TensorBoard folder; each run gets a subfolder (default runs/)")
    p.add_argument("--ckpt", default="checkpoints/meta.pt", help="checkpoint to write (default checkpoints/meta.pt)")
    p.add_argument("--resume", metavar="CKPT", help="continue the run saved in this checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--drives", metavar="DIR", help="meta-train from the recorded drives of several people instead of "
                                                   "decision trees (SPEC 16): every *.pt in DIR is one person's "
                                                   "recording (drive.py --record FILE), one task per person")
    add_common_args(p, checkpoint_config=False)
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    torch.set_default_dtype(torch.float64)
    set_threads(args.threads)
    from torchstack.checkpoint import load_checkpoint
    from torchstack.runs import RunOptions, run, run_config, run_drives, with_iterations

    device = device_of(args.device)
    if args.iters is not None and args.iters < 1:
        raise UsageError(f"--iters {args.iters}: expected a positive number of iterations")
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed {args.seed}: expected a non-negative integer")
    resume = None
    if args.drives is not None and args.resume:
        raise UsageError("--resume does not apply to --drives (meta-training from drives starts afresh)")
    if args.resume:
        resume = load_checkpoint(args.resume, kind="meta")
        if args.config or args.set or args.seed is not None or args.first_order:
            given = run_config(args.config, args.set, args.seed, first_order=args.first_order)
            if {k: v for k, v in given.to_dict().items() if k != "train"} != \
                    {k: v for k, v in resume["config"].to_dict().items() if k != "train"} or \
                    given.train.first_order != resume["config"].train.first_order or \
                    given.train.model != resume["model"]:
                raise UsageError(f"--resume {args.resume}: the config given differs from the checkpoint's "
                                 f"({resume['model']} model); resume without --config/--set/--seed/--first-order")
        config = resume["config"]
        config = with_iterations(config, args.iters)
        if args.ckpt == "checkpoints/meta.pt":
            args.ckpt = args.resume
    else:
        config = run_config(args.config, args.set, args.seed, args.iters, args.first_order)
    writable_file(args.ckpt, "checkpoint")
    writable_dir(args.logdir, "log folder")
    writable_dir(args.data_dir, "data folder")
    opts = RunOptions(args.ckpt, args.logdir, args.data_dir, args.no_progress, args.resume, args.drives)
    if args.drives is not None:
        return run_drives(opts, config, device)
    from torchstack.game.distributed import from_environment, shutdown
    parallel = from_environment(device)
    try:
        return run(opts, config, resume, device, parallel)
    finally:
        shutdown(parallel)


if __name__ == "__main__":
    run_main("train.py", main)
