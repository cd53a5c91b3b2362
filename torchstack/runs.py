"""A command's training run (``train.py``): the data, the state, the TensorBoard writer, the training loop
(:func:`torchstack.training.train`) with its interruptions and errors, and the report it prints; meta-training
from the recorded drives of several people (SPEC 16)."""
from __future__ import annotations

import json
import os
import signal
import sys
import time
from dataclasses import dataclass

from .cli import UsageError


@dataclass
class RunOptions:
    """Where a run reads and writes, and how it shows its progress (``train.py``'s options)."""

    ckpt: str
    logdir: str = "runs"
    data_dir: str = "data"
    no_progress: bool = False
    resume: str | None = None
    """The checkpoint resumed (its path is printed)."""
    drives: str | None = None
    """A folder of people's recordings to meta-train from instead of trees."""


def run_config(config_file: str | None = None, overrides=(), seed: int | None = None, iters: int | None = None,
               first_order: bool = False):
    """The config of a fresh run: a file (JSON or TOML, or the defaults), ``KEY=VALUE`` overrides, the seed, a
    first-order
    MAML, and the iteration count of the model it trains."""
    from .config import load_config
    overrides = list(overrides) + ([f"seed={seed}"] if seed is not None else []) + \
        (["train.first_order=true"] if first_order else [])
    return with_iterations(load_config(config_file, overrides), iters)


def with_iterations(config, iters: int | None):
    """``config`` with the iteration count of the model it trains (``train.features_iterations`` for the structured
    models, ``train.iterations`` for the tabular one) where ``iters`` is given."""
    from dataclasses import replace

    from .learn.models import model_class
    if iters is None:
        return config
    key = model_class(config.train.model).train_keys[2]
    return replace(config, train=replace(config.train, **{key: iters}))


def train_checkpoint(config, ckpt: str, logdir: str = "runs", data_dir: str = "data", device="cpu",
                     progress: bool = False, quiet: bool = True, say=None, drives: str | None = None) -> int:
    """``python train.py`` as a function (one process): meta-trains ``config``'s driver model (on the recorded
    drives of the people in the folder ``drives``, where given: ``train.py --drives``), writes ``ckpt`` and its
    logs; ``quiet``: prints nothing, else through ``say`` (default print). Computes in float64, as the commands do.
    Returns the exit status (0; 130 after Ctrl-C, 1 after a non-finite loss)."""
    import torch

    from .cli import writable_dir, writable_file
    from .game.distributed import LOCAL
    torch.set_default_dtype(torch.float64)
    writable_file(ckpt, "checkpoint")
    writable_dir(logdir, "log folder")
    writable_dir(data_dir, "data folder")
    opts = RunOptions(ckpt, logdir, data_dir, not progress, drives=drives)
    say = (lambda *a, **k: None) if quiet else (say or print)
    if drives is not None:
        return run_drives(opts, config, device, say)
    return run(opts, config, None, device, LOCAL, say)


def open_writer(logdir: str, config, tag: str = ""):
    """A TensorBoard writer in a new subfolder of ``--logdir`` (named by time, seed, model and ``tag``)."""
    from torch.utils.tensorboard import SummaryWriter
    run_name = (time.strftime("%Y%m%d-%H%M%S") + f"-seed{config.scenario.seed}"
                + f"-{config.train.model}" + tag
                + ("-fo" if config.train.first_order else "")
                + ("-terminal" if config.scenario.goal_reward == "terminal" else ""))
    run_dir = os.path.join(logdir, run_name)
    n = 1
    while os.path.exists(run_dir):  # two runs started in the same second keep separate logs
        n += 1
        run_dir = os.path.join(logdir, f"{run_name}-{n}")
    writer = SummaryWriter(run_dir)
    writer.add_text("config", "```\n" + json.dumps(config.to_dict(), indent=1) + "\n```")
    writer.add_text("seed", str(config.scenario.seed))
    return writer, run_dir


def run(args: RunOptions, config, resume, device, parallel, say=None):
    """Data, state, logging and the training loop, on every process of a torchrun launch alike;
    only the writing process (rank 0) prints (``say``: default print), logs and saves."""
    from .game.scenario import build_tables
    from .learn.models import model_of, params_to
    from .training import fresh_state, load_or_generate_data, state_from_checkpoint
    say = (say or print) if parallel.is_writer else (lambda *a, **k: None)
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


def fit(args: RunOptions, config, tables, records, state, parallel, say, tag: str = "", **loop):
    """The training loop with its logs, its errors and the final report; ``loop``: more of
    :func:`torchstack.training.train`'s arguments (``iterate``, ``task``: meta-training from drives)."""
    from .training import Interrupted, NonFiniteError, train
    writer, run_dir = open_writer(args.logdir, config, tag) if parallel.is_writer else (None, None)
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


def report(say, args: RunOptions, config, tables, state, seconds: float, run_dir) -> None:
    """What a finished run prints: its losses, the meta coefficients, where the checkpoint and logs are."""
    from .game.scenario import COEFFICIENTS
    from .learn.models import model_of
    h = state.history
    first = sum(r["loss"] for r in h[:10]) / max(len(h[:10]), 1)
    last = sum(r["loss"] for r in h[-10:]) / max(len(h[-10:]), 1)
    say(f"done: {state.iteration} iterations in {seconds:.1f} s; test loss {first:.3f} (first 10) -> "
        f"{last:.3f} (last 10)")
    model = model_of(config, tables)
    if model.learns_coefficients:
        say("meta coefficients: " + ", ".join(f"{n} = {v:.3f}" for n, v in
                                              zip(COEFFICIENTS, model.coefficients(state.params).tolist())))
    described = model.describe(state.params)
    if "residual/rms" in described:
        say(f"meta residual r: rms {described['residual/rms']:.3f}")
    say(f"checkpoint: {args.ckpt}")
    if run_dir is not None:
        say(f"logs: {run_dir}  (tensorboard --logdir {args.logdir})")


def run_drives(args: RunOptions, config, device, say=print):
    """--drives DIR: meta-training from the recorded drives of several people (SPEC 16), one task per
    person (``torchstack.learn.drives``), in the training loop of the trees."""
    import glob

    from .checkpoint import CheckpointError, load_recording
    from .game.distributed import LOCAL
    from .game.layouts import draws_on_roads
    from .game.scenario import build_tables
    from .learn.drives import drive_data, drives_iterate
    from .learn.models import model_of, params_to
    from .training import fresh_state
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
    say(f"drives: {len(data.rows)} rows of {sum(len(r.drives) for r in recordings)} drives of {len(files)} people "
          f"in {args.drives} (one task per person, people in the order of their file names)")
    state = fresh_state(config, tables)
    state.params = params_to(state.params, device)
    iterate = drives_iterate(model_of(config, tables), tables, data, config.train)
    return fit(args, config, tables, None, state, LOCAL, say, "-drives", iterate=iterate, task="person")
