#!/usr/bin/env python3
"""A person drives with the assistant: a window, her keys, online adaptation to her after every step.

``python drive.py --ckpt checkpoints/meta.pt --record her.drives.pt`` opens a window on the road (pygame-ce:
``pip install -e '.[highway]'``). At every step the assistant announces its action, she presses a key for
hers (arrows: accelerate, decelerate, left, right; space: keep; s: stop; Esc ends the drive), both actions
step the car (SPEC 2), the assistant adapts to her rows (SPEC 12) and plans again. ``--keys FILE`` plays a
file of actions (one a line, as in SPEC 1) through the same code, without a window where there is no
display (or with ``--headless``). ``--record FILE`` keeps every row (docs/formats.md), continued by her
next drive; ``adapt.py --drives FILE`` adapts a meta model to her from it. ``--sim highway``: the car drives
in highway-env (among its cars too, without --record and --profile), which says where it went.
docs/pilot.md: a pilot study.
"""
import importlib
import os

import torch

from torchstack.cli import (
    Parser,
    UsageError,
    add_common_args,
    add_world_arg,
    check_window,
    device_of,
    load_meta_checkpoint,
    open_window,
    parse_state,
    parse_type,
    run_main,
    set_threads,
    world_of,
    writable_file,
)


def parse_args(argv=None):
    p = Parser(prog="drive.py", description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", required=True, help="meta checkpoint written by train.py")
    p.add_argument("--type", help="a simulated twin 1..N for the reports (her true coefficients and her reward); the "
                                  "driver is still the person at the keys")
    p.add_argument("--start", help="start state p,y,v (default: the --type's start, else type 1's)")
    p.add_argument("--record", metavar="FILE", help="record every row of her drives in FILE (atomically after every "
                                                    "step; an existing recording is continued, her next drive)")
    p.add_argument("--profile", metavar="FILE",
                   help="her driver profile (what was learned of her so far): read if it exists (her learning "
                                                     "goes on from it), written after the drive")
    p.add_argument("--keys", metavar="FILE", help="play the actions of FILE (one a line: keep, accelerate, decelerate, "
                                                  "left, right, stop; # comments) instead of her keys")
    p.add_argument("--step-time", type=float, metavar="S", help="a step waits S seconds for her key, then she plays "
                                                                "keep (default: it waits); with --keys in a window, "
                                                                "each scripted key is played after S seconds")
    p.add_argument("--realtime", action="store_true",
                   help="a step every game step's second (highway-env's policy period) with her last key in it, keep "
                        "if none, whether she pressed or not; the next plan is made within the period (the steps "
                        "whose plan took longer are counted)")
    p.add_argument("--headless", action="store_true", help="with --keys: no window, even where there is a display")
    add_world_arg(p, "where the car drives (among a simulator's cars without --record and --profile)")
    p.add_argument("--seed", type=int, help="seed of the announcements' random parts (default: the scenario's)")
    add_common_args(p, checkpoint_config=True)
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    torch.set_default_dtype(torch.float64)
    importlib.import_module("torch._dynamo")  # torch.func's first call imports it, 2 s: here, not after her first key
    from torchstack.checkpoint import check_continues, load_profile, open_recording, save_profile, save_recording
    from torchstack.cli import read_keys
    from torchstack.drive.pilot import PersonDrive, meta_digest, online_assistant
    from torchstack.drive.pilot.session import REALTIME_PERIOD_S, run_person_drive
    from torchstack.drive.pilot.window import has_display
    from torchstack.drive.planning import start_of
    from torchstack.game.scenario import state_of
    from torchstack.learn.models import driver_model
    from torchstack.worlds import world_title

    if args.step_time is not None and not args.step_time > 0:
        raise UsageError(f"--step-time {args.step_time}: expected a number of seconds > 0")
    if args.realtime and args.step_time is not None:
        raise UsageError("--realtime steps every second: it does not go with --step-time")
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed {args.seed}: out of range")
    set_threads(args.threads)
    keys = read_keys(args.keys) if args.keys else None
    if args.headless and keys is None:
        raise UsageError("--headless needs --keys FILE: a person drives in a window")
    windowed = not args.headless and (keys is None or has_display())
    if windowed:
        check_window()
    ck, config = load_meta_checkpoint(args.ckpt, args.config, args.set)
    sc = config.scenario
    twin = parse_type(args.type, sc.num_types) if args.type is not None else None
    default = start_of(sc, 0 if twin is None else twin)
    if args.start is None and default is None:
        raise UsageError("this scenario gives no start state: give --start p,y,v")
    start = parse_state(args.start or ",".join(map(str, default)), sc)
    world = world_of(args.sim, config, device_of(args.device))  # where the car drives; the assistant plans on its game
    tables = world.tables
    if (args.record or args.profile) and not world.road.steps_shared:
        raise UsageError(f"--record and --profile among {world_title(args.sim)}'s cars are not built: her rows' "
                         "plans are made on each step's abstraction of the cars, which neither file keeps; drive "
                         "without them")
    rec = open_recording(args.record, tables) if args.record else None
    state = {}
    if args.profile and os.path.exists(args.profile):
        state = load_profile(args.profile, driver_model(ck["model"], tables, config.train), tables)
        state.pop("driver_type")
    elif args.profile:
        writable_file(args.profile, "profile")
    elif rec is not None and rec.drives:  # her learning goes on from her recorded drives
        check_continues(args.record, rec, ck)
        state = rec.assistant_state(tables.next_state.device)
    assistant = online_assistant(config, ck, tables, state, road=world.road)
    seed = sc.seed if args.seed is None else args.seed
    picture = windowed and not world.exact  # a simulator's own picture of her car, below the grid
    drive = PersonDrive(assistant, start, twin, torch.Generator().manual_seed(seed), world=world, seed=seed,
                        frames=picture)
    if not world.exact:
        print(f"{world_title(args.sim)}: the car drives there from {list(state_of(sc, drive.x))}")
    window = None
    if windowed:
        window = open_window(sc, picture=picture)
        print(f"window: {'x'.join(map(str, window.screen.get_size()))} (pygame-ce {window.pygame.version.ver})")
    record = None if rec is None else (rec, lambda r: save_recording(args.record, r))
    try:
        code = run_person_drive(drive, print, keys, window, args.step_time, record, os.path.abspath(args.ckpt),
                                meta_digest(ck), twin, realtime=REALTIME_PERIOD_S if args.realtime else None)
        if rec is not None:
            print(f"recording: {args.record} ({len(rec.drives)} drives, {len(rec)} rows)")
    finally:
        if window is not None:
            window.close()
        world.close()
    if not world.exact:
        mismatch = drive.episode.mismatch
        print(f"{world_title(args.sim)}: {sum(bool(m) for m in mismatch)} of {len(mismatch)} steps differ from the "
              f"game's prediction")
    if args.profile:
        save_profile(args.profile, assistant, -1 if twin is None else twin, source=os.path.abspath(args.ckpt))
        print(f"profile: {args.profile}")
    return code


if __name__ == "__main__":
    run_main("drive.py", main)
