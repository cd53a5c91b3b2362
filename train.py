#!/usr/bin/env python3
"""Meta-train the driver's utility (paper Alg. 1-2): ``python train.py``.

Generates (or reloads) the decision trees, runs successive meta-learning with the MAML step
on composite utilities, logs the losses to TensorBoard and writes a checkpoint of the meta
utility for ``adapt.py`` and ``evaluate.py``.
"""
import json
import os
import signal
import sys
import time

import torch

from torchstack.cli import Parser, UsageError, add_common_args, device_of, run_main, writable_dir, writable_file
from torchstack.config import load_config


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
    from torchstack.checkpoint import load_checkpoint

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
    if args.drives is not None and args.resume:
        raise UsageError("--resume does not apply to --drives (meta-training from drives starts afresh)")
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

        from torchstack.learn.models import model_class
        key = model_class(config.train.model).train_keys[2]
        config = replace(config, train=replace(config.train, **{key: args.iters}))
    writable_file(args.ckpt, "checkpoint")
    writable_dir(args.logdir, "log folder")
    writable_dir(args.data_dir, "data folder")
    if args.drives is not None:
        return run_drives(args, config, device)

    from torchstack.game.distributed import from_environment, shutdown
    parallel = from_environment(device)
    try:
        return run(args, config, resume, device, parallel)
    finally:
        shutdown(parallel)


def open_writer(args, config, tag: str = ""):
    """A TensorBoard writer in a new subfolder of ``--logdir`` (named by time, seed, model and ``tag``)."""
    from torch.utils.tensorboard import SummaryWriter
    run_name = (time.strftime("%Y%m%d-%H%M%S") + f"-seed{config.scenario.seed}"
                + f"-{config.train.model}" + tag
                + ("-fo" if config.train.first_order else "")
                + ("-terminal" if config.scenario.goal_reward == "terminal" else ""))
    run_dir = os.path.join(args.logdir, run_name)
    n = 1
    while os.path.exists(run_dir):  # two runs started in the same second keep separate logs
        n += 1
        run_dir = os.path.join(args.logdir, f"{run_name}-{n}")
    writer = SummaryWriter(run_dir)
    writer.add_text("config", "```\n" + json.dumps(config.to_dict(), indent=1) + "\n```")
    writer.add_text("seed", str(config.scenario.seed))
    return writer, run_dir


def run(args, config, resume, device, parallel):
    """Data, state, logging and the training loop, on every process of a torchrun launch alike;
    only the writing process (rank 0) prints, logs and saves."""
    from torchstack.game.scenario import build_tables
    from torchstack.learn.models import model_of, params_to
    from torchstack.training import fresh_state, load_or_generate_data, state_from_checkpoint
    say = print if parallel.is_writer else (lambda *a, **k: None)
    tables = build_tables(config.scenario)
    records, data_file, reloaded = load_or_generate_data(config, tables, args.data_dir, parallel)
    say(f"data: {'reloaded' if reloaded else 'generated'} {len(records)} rows "
        f"({config.train.trees_per_type} trees x {config.scenario.num_types} types) in {data_file}")
    if parallel.world_size > 1:
        say(f"{parallel.world_size} processes: the states of each stage are sharded across them "
            "(docs/performance.md, 'Several processes')")
    tables = tables.to(device)
    records = records.to(device)
    if resume is not None:
        state = state_from_checkpoint(resume, device)
        total = model_of(config, tables).steps(config.train)[2]
        say(f"resuming {args.resume} at iteration {state.iteration} of {total}")
    else:
        state = fresh_state(config, tables)
        state.params = params_to(state.params, device)
    return fit(args, config, tables, records, state, parallel, say)


def fit(args, config, tables, records, state, parallel, say, tag: str = "", **loop):
    """The training loop with its logs, its errors and the final report; ``loop``: more of
    :func:`torchstack.training.train`'s arguments (``iterate``, ``task``: meta-training from drives)."""
    from torchstack.training import Interrupted, NonFiniteError, train
    writer, run_dir = open_writer(args, config, tag) if parallel.is_writer else (None, None)
    stop_requested = None
    if parallel.world_size > 1:  # every process stops after the same iteration (training.train)
        flag = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: flag.append(True))
        stop_requested = lambda: bool(flag)  # noqa: E731
    launcher = "python" if parallel.world_size == 1 else f"torchrun --nproc_per_node={parallel.world_size}"
    t0 = time.time()
    try:
        state = train(config, tables, records, state, args.ckpt, writer, progress=not args.no_progress,
                      parallel=parallel, stop_requested=stop_requested, **loop)
    except Interrupted as e:
        say(f"train.py: {e}" + ("" if loop else f"; resume with: {launcher} train.py --resume {args.ckpt}"),
            file=sys.stderr)
        return 130
    except NonFiniteError as e:
        say(f"train.py: error: {e}; training stopped, the last good checkpoint (if any) is kept at {args.ckpt}",
            file=sys.stderr)
        return 1
    except RuntimeError as e:
        if parallel.world_size == 1:
            raise
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
        print(f"train.py: error: process {parallel.rank} of {parallel.world_size} lost the others after iteration "
              f"{state.iteration} ({first}); a process died? The last checkpoint written (if any) is kept at "
              f"{args.ckpt}", file=sys.stderr)
        return 1
    finally:
        if writer is not None:
            writer.close()
    report(say, args, config, tables, state, time.time() - t0, run_dir)
    return 0

def report(say, args, config, tables, state, seconds: float, run_dir) -> None:
    """What a finished run prints: its losses, the meta coefficients, where the checkpoint and logs are."""
    from torchstack.game.scenario import COEFFICIENTS
    from torchstack.learn.models import model_of
    h = state.history
    first = sum(r["loss"] for r in h[:10]) / max(len(h[:10]), 1)
    last = sum(r["loss"] for r in h[-10:]) / max(len(h[-10:]), 1)
    say(f"done: {state.iteration} iterations in {seconds:.1f} s; test loss {first:.3f} (first 10) -> "
        f"{last:.3f} (last 10)")
    model = model_of(config, tables)
    if model.kind != "tabular":
        say("meta coefficients: " + ", ".join(f"{n} = {v:.3f}" for n, v in
                                              zip(COEFFICIENTS, model.coefficients(state.params).tolist())))
    described = model.describe(state.params)
    if "residual/rms" in described:
        say(f"meta residual r: rms {described['residual/rms']:.3f}")
    say(f"checkpoint: {args.ckpt}")
    if run_dir is not None:
        say(f"logs: {run_dir}  (tensorboard --logdir {args.logdir})")


def run_drives(args, config, device):
    """--drives DIR: meta-training from the recorded drives of several people (SPEC 16), one task per
    person (``torchstack.learn.drives``), in the training loop of the trees."""
    import glob

    from torchstack.checkpoint import CheckpointError, load_recording
    from torchstack.game.distributed import LOCAL
    from torchstack.game.layouts import draws_on_roads
    from torchstack.game.scenario import build_tables
    from torchstack.learn.drives import drive_data, drives_iterate
    from torchstack.learn.models import model_of, params_to
    from torchstack.training import fresh_state
    if config.train.model == "tabular":
        raise UsageError("--drives: the tabular model has no structured rows to learn from drives (SPEC 10); "
                         "use train.model = residual or features")
    if config.scenario.traffic or draws_on_roads(config):
        raise UsageError("--drives: meta-learning from drives among traffic or on random layouts is not built "
                         "(one road without traffic)")
    if not os.path.isdir(args.drives):
        raise UsageError(f"--drives {args.drives!r}: not a folder of recordings")
    files = sorted(glob.glob(os.path.join(glob.escape(args.drives), "*.pt")))
    if len(files) < 2:
        raise UsageError(f"--drives {args.drives!r}: {len(files)} recording(s) (*.pt); meta-learning needs the "
                         "drives of at least 2 people, one file per person")
    tables = build_tables(config.scenario)
    recordings = []
    for path in files:
        rec = load_recording(path, tables)
        if not len(rec):
            raise CheckpointError(f"recording {path!r} holds no rows yet")
        recordings.append(rec)
    tables = tables.to(device)
    data = drive_data(recordings, device)
    print(f"drives: {len(data.rows)} rows of {sum(len(r.drives) for r in recordings)} drives of {len(files)} people "
          f"in {args.drives} (one task per person, people in the order of their file names)")
    state = fresh_state(config, tables)
    state.params = params_to(state.params, device)
    iterate = drives_iterate(model_of(config, tables), tables, data, config.train)
    return fit(args, config, tables, None, state, LOCAL, print, "-drives", iterate=iterate, task="person")


if __name__ == "__main__":
    run_main("train.py", main)
