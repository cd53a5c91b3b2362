#!/usr/bin/env python3
"""A person drives with the assistant: a window, her keys, online adaptation to her after every step.

``python drive.py --ckpt checkpoints/meta.pt --record her.drives.pt`` opens a window on the road (pygame-ce:
``pip install -e '.[highway]'``). At every step the assistant announces its action, she presses a key for
hers (arrows: accelerate, decelerate, left, right; space: keep; s: stop; Esc ends the drive), both actions
step the car (SPEC 2), the assistant adapts to her rows (SPEC 12) and plans again. ``--keys FILE`` plays a
file of actions (one a line, as in SPEC 1) through the same code, without a window where there is no
display (or with ``--headless``). ``--record FILE`` keeps every row (docs/formats.md), continued by her
next drive; ``adapt.py --drives FILE`` adapts a meta model to her from it. ``--sim highway``: the car drives
in highway-env (among its cars too, without --record and --profile), which says where it went. docs/pilot.md: a pilot study.
"""
import importlib
import os
import sys
import time

import torch

from torchstack.cli import (
    Parser,
    UsageError,
    add_common_args,
    device_of,
    load_meta_checkpoint,
    parse_state,
    parse_type,
    require_highway,
    run_main,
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
    p.add_argument("--profile", metavar="FILE", help="her driver profile (what was learned of her so far): read if it exists (her learning "
                                                     "goes on from it), written after the drive")
    p.add_argument("--keys", metavar="FILE", help="play the actions of FILE (one a line: keep, accelerate, decelerate, "
                                                  "left, right, stop; # comments) instead of her keys")
    p.add_argument("--step-time", type=float, metavar="S", help="a step waits S seconds for her key, then she plays "
                                                                "keep (default: it waits); with --keys in a window, "
                                                                "each scripted key is played after S seconds")
    p.add_argument("--headless", action="store_true", help="with --keys: no window, even where there is a display")
    p.add_argument("--sim", choices=("grid", "highway"), default="grid",
                   help="where the car drives: the game's grid (default) or highway-env (the assistant "
                        "plans on the abstraction of each highway-env state; among cars without --record and --profile)")
    p.add_argument("--seed", type=int, help="seed of the announcements' random parts (default: the scenario's)")
    p.add_argument("--threads", type=int, default=1, help="torch's CPU threads (default 1: a step's tensors are small, "
                                                          "and more threads wait on each other; benchmarks/drive_latency.py)")
    add_common_args(p, checkpoint_config=True)
    return p.parse_args(argv)


def has_display() -> bool:
    """Whether a window can be shown: an X or Wayland display on Linux and the BSDs (SDL's ``dummy`` driver
    shows nothing), else the platform's own."""
    driver = os.environ.get("SDL_VIDEODRIVER", "")
    if driver == "dummy":
        return False
    if sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")) and driver in ("", "x11", "wayland"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def main(argv=None):
    args = parse_args(argv)
    torch.set_default_dtype(torch.float64)
    importlib.import_module("torch._dynamo")  # torch.func's first call imports it, 2 s: here, not after her first key
    from torchstack.checkpoint import check_continues, load_profile, open_recording, save_profile
    from torchstack.cli import read_keys
    from torchstack.drive.pilot.person import PersonDrive
    from torchstack.drive.pilot.session import online_assistant
    from torchstack.drive.planning.starts import start_of
    from torchstack.game.scenario import build_tables
    from torchstack.learn.models import driver_model

    if args.step_time is not None and not args.step_time > 0:
        raise UsageError(f"--step-time {args.step_time}: expected a number of seconds > 0")
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed {args.seed}: out of range")
    if args.threads < 1:
        raise UsageError(f"--threads {args.threads}: expected 1 or more")
    torch.set_num_threads(args.threads)
    keys = read_keys(args.keys) if args.keys else None
    if args.headless and keys is None:
        raise UsageError("--headless needs --keys FILE: a person drives in a window")
    windowed = not args.headless and (keys is None or has_display())
    if windowed:
        from torchstack.drive.pilot.window import require_pygame
        try:
            require_pygame()
        except ImportError as e:
            raise UsageError(str(e)) from None
        if not has_display():
            raise UsageError("no display to open a window on: drive on a desktop (DISPLAY set), under xvfb-run, or "
                             "play a key file without a window: --keys FILE")
    ck, config = load_meta_checkpoint(args.ckpt, args.config, args.set)
    sc = config.scenario
    twin = parse_type(args.type, sc.num_types) if args.type is not None else None
    default = start_of(sc, 0 if twin is None else twin)
    if args.start is None and default is None:
        raise UsageError("this scenario gives no start state: give --start p,y,v")
    start = parse_state(args.start or ",".join(map(str, default)), sc)
    sim = None
    if args.sim == "highway":  # highway-env moves the car; the assistant learns on its planning tables (SPEC 15)
        require_highway()
        from torchstack.game.solver import LeaderSolverOptions
        from torchstack.worlds.highway import HighwayAssistant
        sim = HighwayAssistant(config, LeaderSolverOptions.from_config(config.solver), device=device_of(args.device))
        tables = sim.tables
        model = sim.online_model(driver_model(ck["model"], tables, config.train))
        if (args.record or args.profile) and not sim.without_cars:
            raise UsageError("--record and --profile among highway-env's cars are not built: her rows' plans are made on "
                             "each step's abstraction of the cars, which neither file keeps; drive without them")
    else:
        tables = build_tables(sc).to(device_of(args.device))
        model = driver_model(ck["model"], tables, config.train)
    rec = open_recording(args.record, tables) if args.record else None
    state = {}
    if args.profile and os.path.exists(args.profile):
        state = load_profile(args.profile, model, tables)
        state.pop("driver_type")
    elif args.profile:
        writable_file(args.profile, "profile")
    elif rec is not None and rec.drives:  # her learning goes on from her recorded drives
        check_continues(args.record, rec, ck)
        state = rec.assistant_state(tables.next_state.device)
    assistant = online_assistant(config, ck, tables, state, model=model, road=None if sim is None else sim.online_road())
    gen = torch.Generator().manual_seed(sc.seed if args.seed is None else args.seed)
    world = None
    if sim is not None:
        from torchstack.game.scenario import state_of
        from torchstack.worlds.highway import HighwayWorld
        world = HighwayWorld(sim, state_of(sc, start), sc.seed if args.seed is None else args.seed, road=assistant.road)
        print(f"highway-env: the car drives there from {list(state_of(sc, world.x))}")
        start = world.x
    drive = PersonDrive(assistant, start, twin, gen, world=world)
    window = None
    if windowed:
        from torchstack.drive.pilot.window import Window
        try:
            window = Window(sc)
        except Exception as e:  # pygame.error: SDL found no usable display
            raise UsageError(f"cannot open a window ({e}): play a key file without one: --keys FILE --headless") \
                from None
        print(f"window: {'x'.join(map(str, window.screen.get_size()))} (pygame-ce {window.pygame.version.ver})")
    try:
        code = run_drive(args, drive, rec, keys, window, ck, twin)
    finally:
        if window is not None:
            window.close()
        if world is not None:
            world.close()
            print(f"highway-env: {sum(bool(m) for m in world.mismatch)} of {len(world.mismatch)} steps differ from the "
                  f"game's prediction")
    if args.profile:
        save_profile(args.profile, assistant, -1 if twin is None else twin, source=os.path.abspath(args.ckpt))
        print(f"profile: {args.profile}")
    return code


def run_drive(args, drive, rec, keys, window, ck, twin):
    """The drive, a step at a time: announce, her key (or the file's), the step, adaptation, the next frame;
    each row recorded as it is made. Returns the exit status (130 after Ctrl-C, her rows kept)."""
    from torchstack.checkpoint import save_recording
    from torchstack.drive.pilot.session import coefficient_lines, meta_digest
    from torchstack.drive.pilot.window import frame_of
    from torchstack.game.scenario import action_name, state_of
    from torchstack.learn.features import true_coefficients
    a, sc = drive.assistant, drive.assistant.tables.config
    meta_w = None if a.model.kind == "tabular" else a.model.coefficients(a.theta_meta[0]).tolist()
    true_w = None if twin is None or not sc.driver_types[twin].has_coefficients \
        else true_coefficients(a.tables)[twin].tolist()
    number = drive.index if rec is None else rec.begin(drive.x, os.path.abspath(args.ckpt), meta_digest(ck),
                                                       a.model.kind, twin, args.step_time)
    drive.index = number
    frame = lambda: frame_of(drive, meta_w, true_w, args.step_time)  # noqa: E731
    print(f"drive {number} of this driver" + ("" if twin is None else f" (simulated twin: type {twin + 1})")
          + f", {a.model.kind} model learning from her keys; start {list(state_of(sc, drive.x))}, goal {list(sc.goal)}")
    print(f"{'step':>4}  {'state [p,y,v]':<14} {'assistant':<11} {'her action':<11} {'explored':<8} coefficients")
    if window is not None:
        window.show(frame())
    code, latency, used = 0, [], 0
    try:
        while not drive.over:
            turn = drive.turn()
            if keys is not None:
                if used == len(keys):
                    drive.stop("script")
                    break
                if window is not None and not window.pause(args.step_time or 0.0):
                    drive.stop("quit")
                    break
                kind, b = "key", keys[used]
                used += 1
            else:
                kind, b = window.wait_key(args.step_time)
                if kind == "quit":
                    drive.stop("quit")
                    break
            t0 = time.perf_counter()
            row = drive.answer(b, timed_out=kind == "timeout")
            shown = frame()  # the next announcement is planned here
            if window is not None:
                window.show(shown)
            latency.append(time.perf_counter() - t0)
            c = row.coefficients
            print(f"{row.step:>4}  {str(list(state_of(sc, row.state))):<14} {action_name(turn.a):<11} "
                  f"{action_name(b) + (' (time)' if kind == 'timeout' else ''):<11} "
                  f"{'yes' if row.explored else 'no':<8} " + ("-" if c is None else " ".join(f"{v:.2f}" for v in c)))
            if rec is not None:
                rec.add(row, a.theta)
                save_recording(args.record, rec)
    except KeyboardInterrupt:
        drive.stop("quit")
        code = 130
    ep = drive.finish()
    if rec is not None:
        rec.end(drive.outcome, a.theta)
        save_recording(args.record, rec)
    print(f"{ep.steps:>4}  {str(list(state_of(sc, ep.states[-1]))):<14}")
    if keys is not None and used < len(keys):
        print(f"note: {len(keys) - used} of the {len(keys)} keys were not played (the drive ended first)")
    print(f"reached goal: {'yes' if ep.reached else 'no'}; " + ("crashed; " if ep.crashed else "")
          + f"steps: {ep.steps}; ended: {drive.outcome}"
          + ("" if twin is None else f"; her twin's accumulated reward: {ep.total_reward:.3f}"))
    for line in coefficient_lines(a.model, a.params, a.theta_meta[0], a.tables, twin):
        print(line)
    if latency:
        ms = sorted(1000 * t for t in latency)
        print(f"key to next frame: median {ms[len(ms) // 2]:.0f} ms, slowest {ms[-1]:.0f} ms over {len(ms)} steps")
    if rec is not None:
        print(f"recording: {args.record} ({len(rec.drives)} drives, {len(rec)} rows)")
    if window is not None and code == 0:
        window.show(frame())
        if keys is None:
            window.wait_key(None, any_key=True)
        else:
            window.pause(args.step_time or 0.0)
    return code


if __name__ == "__main__":
    run_main("drive.py", main)
