#!/usr/bin/env python3
"""Adapt the meta utility to one driver type and drive her (paper Alg. 3 and 4).

``python adapt.py --type 3 --ckpt checkpoints/meta.pt`` adapts the meta utility to driver
type 3, saves the adapted utility next to the checkpoint, drives that driver from her paper
start state by receding horizon with the adapted utility, prints the trajectory and saves a
figure of it.
"""
import os

import torch

from torchstack.cli import (
    Parser,
    UsageError,
    add_common_args,
    add_world_arg,
    device_of,
    in_range,
    load_meta_checkpoint,
    parse_state,
    parse_type,
    run_main,
    set_threads,
    world_of,
    writable_dir,
)


def parse_args(argv=None):
    p = Parser(prog="adapt.py", description=__doc__.splitlines()[0])
    p.add_argument("--type", help="driver type, 1..5 as in the paper (with --drives FILE: optional, a simulated twin "
                                  "for the report)")
    p.add_argument("--ckpt", required=True, help="meta checkpoint written by train.py")
    p.add_argument("--start", help="start state p,y,v (default: the paper's start for this type)")
    p.add_argument("--iters", type=int, help="adaptation iterations C (default adapt.iterations = 20)")
    p.add_argument("--trees", type=int, help="trees per adaptation iteration K (default adapt.trees = 10)")
    p.add_argument("--alpha", type=float, help="adaptation step size of w (default adapt.features_alpha = 0.1; the "
                                               "residual model's step on r is adapt.residual_alpha), or of the tabular "
                                               "utility (adapt.alpha = 0.01, the paper's)")
    p.add_argument("--seed", type=int, help="seed of the tree sampling (default: the checkpoint's seed)")
    p.add_argument("--out", help="folder for the adapted utility and the figure (default: the checkpoint's)")
    p.add_argument("--online", action="store_true",
                   help="learn her from her own drives instead of decision trees (SPEC 12): adapt after every step "
                        "and choose each announcement by online.explore (default: the information criterion)")
    p.add_argument("--drives",
                   help="--online: drives in a row (default 1); without --online: FILE, her recorded drives "
                                    "(drive.py --record) to adapt to, alone (SPEC 16: no trees, no --type)")
    p.add_argument("--profile", help="--online: her driver profile; read if it exists, written (atomically) after "
                                     "every drive")
    p.add_argument("--logdir", help="--online: TensorBoard folder for the coefficients and the regret per drive")
    add_world_arg(p, "where she drives after adaptation (or, with --online, while it learns)")
    p.add_argument("--video", metavar="DIR",
                   help="in a simulator (--sim highway or sumo): save the drive as a video (mp4) in DIR")
    add_common_args(p, checkpoint_config=True)
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    torch.set_default_dtype(torch.float64)
    set_threads(args.threads)
    from torchstack.drive.planning import start_of
    from torchstack.evaluation.one_driver import with_adaptation
    from torchstack.game.distributed import from_environment, shutdown

    device = device_of(args.device)
    ck, config = load_meta_checkpoint(args.ckpt, args.config, args.set)
    sc = config.scenario
    if args.drives is not None and not args.online:  # a person's recorded drives (SPEC 16)
        return adapt_to_drives(args, ck, config, device)
    if args.type is None:
        raise UsageError("--type is required (a driver type 1..N), unless adapting to recorded drives: --drives FILE")
    if args.drives is not None:
        if not args.drives.isdigit():
            raise UsageError(f"--drives {args.drives!r}: with --online, a number of drives")
        args.drives = int(args.drives)
    k = parse_type(args.type, sc.num_types)
    if args.start is None and start_of(sc, k) is None:
        raise UsageError(f"type {k + 1} has no start state in this scenario: give --start p,y,v "
                         f"(or set driver_types[{k}].start in the config)")
    start = parse_state(args.start or ",".join(map(str, start_of(sc, k))), sc)
    world = world_of(args.sim, config, device)
    if args.video and world.exact:
        raise UsageError("--video records a drive in a simulator: add --sim highway or --sim sumo")
    if args.video:
        writable_dir(args.video, "video folder")
    for name in () if args.online else ("drives", "profile", "logdir"):
        if getattr(args, name) is not None:
            raise UsageError(f"--{name} needs --online")
    in_range(("--drives", args.drives, lambda v: v >= 1), ("--iters", args.iters, lambda v: v >= 0),
             ("--trees", args.trees, lambda v: v >= 1), ("--alpha", args.alpha, lambda v: v > 0),
             ("--seed", args.seed, lambda v: v >= 0))
    config = with_adaptation(config, ck["model"], args.iters, args.trees, args.alpha)
    seed = args.seed if args.seed is not None else sc.seed
    out = writable_dir(args.out or os.path.dirname(os.path.abspath(args.ckpt)), "output folder")
    stem = os.path.splitext(os.path.basename(args.ckpt))[0]
    parallel = from_environment(device)  # torchrun: each DP stage's states are sharded (docs/performance.md)
    try:
        if args.online:
            return drive_online(args, config, ck, world, k, start, seed, out, stem, device, parallel)
        return drive(args, config, ck, world, k, start, seed, out, stem, device, parallel)
    finally:
        world.close()
        shutdown(parallel)


def drive(args, config, ck, world, k, start, seed, out, stem, device, parallel):
    """Adaptation, the adapted checkpoint, the drive and its figure; only rank 0 prints and writes."""
    from torchstack.evaluation.one_driver import adapt_and_drive
    from torchstack.game.scenario import build_tables
    from torchstack.training import load_or_generate_data
    records, _, _ = load_or_generate_data(config, build_tables(config.scenario),
                                          writable_dir(args.data_dir, "data folder"), parallel)
    adapt_and_drive(say_of(parallel), ck, config, world, k, start, seed, records, out, stem,
                    os.path.abspath(args.ckpt), args.video, parallel, device)
    return 0


def drive_online(args, config, ck, world, k, start, seed, out, stem, device, parallel):
    """--online: drive her ``--drives`` times from ``start`` in the world, learning from her rows as it goes."""
    from torchstack.evaluation.one_driver import learn_online_and_drive
    learn_online_and_drive(say_of(parallel), world, ck, config, k, start, seed, args.drives or 1, out, stem,
                           os.path.abspath(args.ckpt), args.profile, args.logdir, parallel)
    return 0


def say_of(parallel):
    """print on the writing process (rank 0 under torchrun), nothing on the others."""
    return print if parallel.is_writer else (lambda *a, **kw: None)


def adapt_to_drives(args, ck, config, device):
    """--drives FILE: the meta model adapted to her recorded drives alone, saved (SPEC 12's loss, SPEC 16)."""
    from torchstack.evaluation.one_driver import adapt_to_recording
    from torchstack.worlds import world_class
    for name in ("profile", "logdir", "video", "trees", "seed"):
        if getattr(args, name) is not None:
            raise UsageError(f"--{name} does not apply to adaptation from recorded drives (--drives FILE)")
    if not world_class(args.sim).exact:
        raise UsageError(f"--drives FILE: adaptation from recorded drives runs on the grid (drop --sim {args.sim})")
    in_range(("--iters", args.iters, lambda v: v >= 0), ("--alpha", args.alpha, lambda v: v > 0))
    twin = parse_type(args.type, config.scenario.num_types) if args.type is not None else None
    out = args.out or os.path.dirname(os.path.abspath(args.ckpt))
    path = adapt_to_recording(print, ck, config, args.ckpt, args.drives, out, twin, args.start, args.iters, args.alpha,
                              device)
    print(f"adapted utility: {path}")
    return 0


if __name__ == "__main__":
    run_main("adapt.py", main)
