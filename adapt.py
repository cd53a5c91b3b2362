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
    device_of,
    load_meta_checkpoint,
    parse_state,
    parse_type,
    require_highway,
    run_main,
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
    p.add_argument("--drives", help="--online: drives in a row (default 1); without --online: FILE, her recorded drives "
                                    "(drive.py --record) to adapt to, alone (SPEC 16: no trees, no --type)")
    p.add_argument("--profile", help="--online: her driver profile; read if it exists, written (atomically) after "
                                     "every drive")
    p.add_argument("--logdir", help="--online: TensorBoard folder for the coefficients and the regret per drive")
    p.add_argument("--sim", choices=("grid", "highway"), default="grid",
                   help="where she drives after adaptation (or, with --online, while it learns): the game's grid "
                        "(default) or highway-env (SPEC 15; pip install -e '.[highway]')")
    p.add_argument("--video", metavar="DIR", help="--sim highway: save the drive as a video (mp4) in DIR")
    add_common_args(p, checkpoint_config=True)
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    torch.set_default_dtype(torch.float64)
    from dataclasses import replace

    from torchstack.drive.planning.starts import start_of

    device = device_of(args.device)
    ck, config = load_meta_checkpoint(args.ckpt, args.config, args.set)
    sc = config.scenario
    if args.drives is not None and not args.online:  # a person's recorded drives (SPEC 16)
        return adapt_to_drives(args, ck, config, device)
    if args.type is None:
        raise UsageError("--type is required (a driver type 1..N), unless adapting to recorded drives: --drives FILE")
    if args.drives is not None:
        try:
            args.drives = int(args.drives)
        except ValueError:
            raise UsageError(f"--drives {args.drives!r}: with --online, a number of drives") from None
    k = parse_type(args.type, sc.num_types)
    if args.start is None and start_of(sc, k) is None:
        raise UsageError(f"type {k + 1} has no start state in this scenario: give --start p,y,v "
                         f"(or set driver_types[{k}].start in the config)")
    start = parse_state(args.start or ",".join(map(str, start_of(sc, k))), sc)
    ad = config.adapt
    if args.video and args.sim != "highway":
        raise UsageError("--video records a drive in highway-env: add --sim highway")
    if args.sim == "highway":
        require_highway()
        if args.video:
            writable_dir(args.video, "video folder")
    if not args.online:
        for name in ("drives", "profile", "logdir"):
            if getattr(args, name) is not None:
                raise UsageError(f"--{name} needs --online")
    for name, val, ok in (("--drives", args.drives, lambda v: v >= 1),
                          ("--iters", args.iters, lambda v: v >= 0), ("--trees", args.trees, lambda v: v >= 1),
                          ("--alpha", args.alpha, lambda v: v > 0), ("--seed", args.seed, lambda v: v >= 0)):
        if val is not None and not ok(val):
            raise UsageError(f"{name} {val}: out of range")
    from torchstack.learn.models import model_class
    step = model_class(ck["model"]).adapt_key  # the model's step size
    ad = replace(ad, iterations=args.iters if args.iters is not None else ad.iterations,
                 trees=args.trees or ad.trees, **{step: args.alpha or getattr(ad, step)})
    config = replace(config, adapt=ad).validate()
    seed = args.seed if args.seed is not None else sc.seed
    out = writable_dir(args.out or os.path.dirname(os.path.abspath(args.ckpt)), "output folder")
    stem = os.path.splitext(os.path.basename(args.ckpt))[0]

    from torchstack.game.distributed import from_environment, shutdown
    parallel = from_environment(device)  # torchrun: each DP stage's states are sharded (docs/performance.md)
    try:
        if args.online:
            return drive_online(args, config, ck, sc, k, start, seed, out, stem, device, parallel)
        return drive(args, config, ck, sc, k, start, ad, step, seed, out, stem, device, parallel)
    finally:
        shutdown(parallel)


def drive(args, config, ck, sc, k, start, ad, step, seed, out, stem, device, parallel):
    """Adaptation, the adapted checkpoint, the drive and its figure; only rank 0 prints and writes."""
    from torchstack.checkpoint import model_checkpoint, save_atomic
    from torchstack.drive.planning.drives import run_episode
    from torchstack.drive.planning.plans import make_plan
    from torchstack.game.scenario import action_name, build_tables, state_of
    from torchstack.game.solver import LeaderSolverOptions
    from torchstack.learn.adaptation import adapt_parameters
    from torchstack.learn.models import model_of, params_to
    from torchstack.plots import save_trajectory_figure
    from torchstack.training import load_or_generate_data, training_pool
    say = print if parallel.is_writer else (lambda *a, **kw: None)
    tables = build_tables(sc)
    records, _, _ = load_or_generate_data(config, tables, writable_dir(args.data_dir, "data folder"), parallel)
    pool = training_pool(config, records).of_type(k)
    tables_d = tables.to(device)
    model = model_of(config, tables_d)  # her trees may be drawn among traffic (SPEC 14)
    p_meta = params_to(ck["params"], device)
    params = adapt_parameters(model, p_meta, pool.to(device), ad, torch.Generator().manual_seed(seed),
                              LeaderSolverOptions.from_config(config.solver), parallel=parallel)
    adapted_path = os.path.join(out, f"{stem}.type{k + 1}.adapted.pt")
    solver, pc = LeaderSolverOptions.from_config(config.solver), config.plan
    choice, plan_params, sim = None, params, None
    if args.sim == "highway":
        from torchstack.worlds.highway import HighwayAssistant
        sim = HighwayAssistant(config, solver, parallel, device)
    if config.adapt.plan_choice == "guarded" and not sc.traffic and (sim is None or sim.without_cars):  # issue 29
        from torchstack.drive.planning.choice import guarded_plan
        on_tables, on_model, on_config = (tables_d, model, config) if sim is None else \
            (sim.tables, sim.planning_model(model), sim.config)  # the tables the drive plans on
        choice, plan_params, values = guarded_plan(on_tables, on_model, p_meta, params, k, on_config, solver, parallel)
    if parallel.is_writer:
        extra = {} if choice is None else {"plan_kappa": choice}
        if choice is not None and choice < 1:  # what the planner uses for her: the chosen model's utility and decisions
            extra.update(plan_utility=model.utility(plan_params).detach().cpu(),
                         plan_sigma=torch.tensor([float(s) for s in model.sigma(plan_params)]))
        save_atomic(model_checkpoint("adapted", config, model, params, driver_type=k + 1,
                                     source=os.path.abspath(args.ckpt), adapt_seed=seed, **extra), adapted_path)

    if sim is not None:  # Alg. 4 on the abstraction of each highway-env state (SPEC 15)
        ep = sim.drive(sim.model_of("adapted", k, model, plan_params), k, state_of(sc, start), seed, config.step_limit,
                       render=bool(args.video))
    elif sc.traffic:  # a new plan at every step, with the vehicles where they will be (SPEC 14)
        from torchstack.drive.planning.drives import run_traffic_episode
        from torchstack.drive.planning.plans import traffic_planner
        from torchstack.game.layouts import Road, leader_coefficients
        road = Road(tables_d)
        w = model.coefficients(params) if model.kind != "tabular" else leader_coefficients(tables_d)
        planner = traffic_planner(road, model.utility(params), w, k, solver, parallel, pc.terminal_value,
                                  pc.terminal_stages, local=True, sigma=model.sigma(params))  # one drive: each plan on X_set
        ep = run_traffic_episode(road, planner, k, start, config.step_limit)
    else:
        plan = make_plan(tables_d, model.utility(plan_params), k, solver, parallel=parallel, terminal=pc.terminal_value,
                         terminal_stages=pc.terminal_stages, sigma=model.sigma(plan_params))  # with its s_t (SPEC 17)
        ep = run_episode(tables_d, plan, k, start, config.step_limit)
    say(f"{sc.driver_types[k].name}, {model.kind} model adapted with C={ad.iterations}, K={ad.trees}, "
        f"alpha={getattr(ad, step)}; goal {list(sc.goal)} ({sc.goal_reward} goal reward)")
    if model.kind != "tabular":
        say(coefficient_report(tables_d, model, params, p_meta, k))
    if choice is not None:
        say(f"plan: the model {choice:g} of the way from the meta model to the adapted one (adapt.plan_choice = guarded; "
            f"what the adapted model expects of each candidate's plan from kappa = 0 to 1, mean over every start: "
            f"{' / '.join(f'{float(v):.3f}' for v in values)})")
    sim_note = args.sim == "highway"
    say(f"{'step':>4}  {'state [p,y,v]':<14} {'planner':<11} {'driver':<11} reward" + ("   mismatch" if sim_note else ""))
    for i, s in enumerate(ep.states):
        if i < ep.steps:
            say(f"{i:>4}  {str(list(state_of(sc, s))):<14} {action_name(ep.leader_actions[i]):<11} "
                f"{action_name(ep.driver_actions[i]):<11} {ep.rewards[i]:+.3f}"
                + (f"   {', '.join(ep.mismatch[i]) or '-'}" if sim_note else ""))
        else:
            say(f"{i:>4}  {str(list(state_of(sc, s))):<14}")
    say(f"reached goal: {'yes' if ep.reached else 'no'}; " + ("crashed; " if ep.crashed else "") + f"steps: {ep.steps}; "
        f"driver's accumulated reward: {ep.total_reward:.3f}")
    if model.kind == "tabular" and not ep.reached:
        say("why: the tabular model's per-(x, a) offsets are invisible to the data and steer the planner "
            "(docs/results.md); the default driver model learns what the data identify: python train.py")
    fig = os.path.join(out, f"{stem}.type{k + 1}.trajectory.png")
    caption = (f"type {k + 1}, {'adapted utility' if choice in (None, 1.0) else f'guarded plan (kappa {choice:g})'}, "
               f"start {list(state_of(sc, start))}: "
               f"{'reached' if ep.reached else 'crashed before' if ep.crashed else 'did not reach'} the goal "
               f"in {ep.steps} steps")
    if parallel.is_writer and sc.traffic:  # the vehicles move: a frame per step
        from torchstack.plots import save_drive_strip
        save_drive_strip(fig, sc, ep.states, caption)
    elif parallel.is_writer:
        save_trajectory_figure(fig, sc, [ep.states], [caption])
    say(f"adapted utility: {adapted_path}")
    say(f"figure: {fig}")
    if sim_note:
        say(f"highway-env: {sum(bool(m) for m in ep.mismatch)} of {ep.steps} steps differ from the game's prediction; "
            f"{ep.seconds:.2f} s for the drive")
    if args.video and parallel.is_writer:
        path = os.path.join(args.video, f"{stem}.type{k + 1}.highway.mp4")
        save_video(ep.frames, path)
        say(f"video: {path}")
    return 0


def save_video(frames, path: str, fps: int = 2) -> None:
    """The rgb frames of a drive as an mp4 (moviepy), written atomically."""
    from moviepy import ImageSequenceClip
    tmp = os.path.join(os.path.dirname(path), ".tmp-" + os.path.basename(path))
    ImageSequenceClip(list(frames), fps=fps).write_videofile(tmp, logger=None)
    os.replace(tmp, path)


def drive_online(args, config, ck, sc, k, start, seed, out, stem, device, parallel):
    """--online: drive her ``--drives`` times from ``start``, learning from her rows as it goes (SPEC 12)."""
    from torchstack.checkpoint import load_profile, save_profile
    from torchstack.drive.online.assistant import OnlineAssistant
    from torchstack.drive.planning.drives import run_episode
    from torchstack.drive.planning.plans import make_plan
    from torchstack.game.scenario import COEFFICIENTS, action_name, build_tables, state_of
    from torchstack.game.solver import LeaderSolverOptions
    from torchstack.learn.models import driver_model, params_to
    from torchstack.plots import save_trajectory_figure
    say = print if parallel.is_writer else (lambda *a, **kw: None)
    sim = None
    if args.sim == "highway":  # her drives in highway-env, learned from on its planning tables (SPEC 12, 15)
        from torchstack.worlds.highway import HighwayAssistant
        sim = HighwayAssistant(config, LeaderSolverOptions.from_config(config.solver), parallel, device)
        tables = sim.tables
        model = sim.online_model(driver_model(ck["model"], tables, config.train))
        if args.profile and not sim.without_cars:
            raise UsageError("--profile among highway-env's cars is not built: her rows' plans are made on each step's "
                             "abstraction of the cars, which a profile does not keep; drive without --profile")
    else:
        tables = build_tables(sc).to(device)
        model = driver_model(ck["model"], tables, config.train)
    prof = {}
    if args.profile and os.path.exists(args.profile):
        prof = load_profile(args.profile, model, tables, driver_type=k)
        prof.pop("driver_type")
    elif args.profile:
        writable_dir(os.path.dirname(os.path.abspath(args.profile)), "profile folder")
    assistant = OnlineAssistant(tables, model, params_to(ck["params"], device), config.online, config.adapt,
                                config.plan, LeaderSolverOptions.from_config(config.solver), parallel=parallel,
                                road=None if sim is None else sim.online_road(), **prof)
    o = config.online
    say(f"{sc.driver_types[k].name}, {model.kind} model learning online from her drives (explore = {o.explore}"
        + (f", weight {o.weight:g}" if o.explore == "info" else f", epsilon {o.epsilon:g}" if o.explore == "epsilon"
           else "") + (", lambda estimated" if o.estimate_lam else "")
        + (f"; profile {args.profile}: {assistant.drives} earlier drives, {len(assistant.rows)} rows" if prof else "")
        + f"); goal {list(sc.goal)} ({sc.goal_reward} goal reward)")
    solver = LeaderSolverOptions.from_config(config.solver)
    if sim is not None:  # her own utility as the planner's model, in highway-env (per drive: its seed places the cars)
        oracle = sim.model_of("oracle", k, model, None)
        oracles = [sim.drive(oracle, k, state_of(sc, start), seed + d, config.step_limit) for d in range(args.drives or 1)]
    elif sc.traffic:  # her own utility as the planner's model, a new plan at every step (SPEC 14)
        from torchstack.drive.planning.drives import run_traffic_episode
        from torchstack.drive.planning.plans import traffic_planner
        from torchstack.game.layouts import driver_coefficients
        planner = traffic_planner(assistant.road, tables.driver_reward[k], driver_coefficients(tables, k), k, solver,
                                  parallel, config.plan.terminal_value, config.plan.terminal_stages,
                                  sigma=sc.driver_sigma(k))
        oracles = [run_traffic_episode(assistant.road, planner, k, start, config.step_limit)] * (args.drives or 1)
    else:
        oracles = [run_episode(tables, make_plan(tables, tables.driver_reward[k], k, solver, parallel=parallel,
                                                 terminal=config.plan.terminal_value,
                                                 terminal_stages=config.plan.terminal_stages, sigma=sc.driver_sigma(k)),
                               k, start, config.step_limit)] * (args.drives or 1)
    writer = None
    if args.logdir and parallel.is_writer:
        from torch.utils.tensorboard import SummaryWriter
        writer = SummaryWriter(args.logdir)
    gen = torch.Generator().manual_seed(seed)
    trajectories, titles = [], []
    try:
        for d in range(args.drives or 1):
            if sim is not None:
                ep = sim.drive_online(assistant, k, state_of(sc, start), seed + d, config.step_limit, generator=gen)
            else:
                ep = assistant.drive(k, start, gen)
            n = assistant.drives
            say(f"drive {n}:")
            say(f"{'step':>4}  {'state [p,y,v]':<14} {'planner':<11} {'driver':<11} {'explored':<8} coefficients"
                + (" lambda" if o.estimate_lam else ""))
            for i in range(ep.steps):
                c = ep.coefficients[i]
                say(f"{i:>4}  {str(list(state_of(sc, ep.states[i]))):<14} {action_name(ep.leader_actions[i]):<11} "
                    f"{action_name(ep.driver_actions[i]):<11} {'yes' if ep.explored[i] else 'no':<8} "
                    + ("-" if c is None else " ".join(f"{v:.2f}" for v in c))
                    + (f" {ep.lam_hat[i]:.2f}" if o.estimate_lam else ""))
            say(f"{ep.steps:>4}  {str(list(state_of(sc, ep.states[-1]))):<14}")
            oracle = oracles[d]  # on the grid the same drive for every d (no seed moves it)
            regret = oracle.total_reward - ep.total_reward
            say(f"reached goal: {'yes' if ep.reached else 'no'}; " + ("crashed; " if ep.crashed else "")
                + f"steps: {ep.steps}; explored steps: {sum(ep.explored)}; "
                f"driver's accumulated reward: {ep.total_reward:.3f} (oracle {oracle.total_reward:.3f}, regret "
                f"{regret:.3f})" + (f"; highway-env: {sum(bool(m) for m in ep.mismatch)} of {ep.steps} steps differ "
                                    f"from the game's prediction, {ep.seconds:.2f} s" if sim is not None else ""))
            if writer is not None:
                writer.add_scalar("online/regret", regret, n)
                writer.add_scalar("online/explored_steps", sum(ep.explored), n)
                if ep.coefficients and ep.coefficients[-1] is not None:
                    for name, v in zip(COEFFICIENTS, ep.coefficients[-1]):
                        writer.add_scalar(f"online/coefficients/{name}", v, n)
                writer.add_scalar("online/lambda_hat", assistant.lam_hat, n)
                s_hat = assistant.model.engagement(assistant.params)
                if s_hat is not None:
                    writer.add_scalar("online/engagement/s0", float(s_hat[0]), n)
            if args.profile and parallel.is_writer:
                save_profile(args.profile, assistant, k, source=os.path.abspath(args.ckpt))
            trajectories.append(ep.states)
            titles.append(f"type {k + 1}, online, drive {n}: {'reached' if ep.reached else 'did not reach'} the goal "
                          f"in {ep.steps} steps ({sum(ep.explored)} explored" + ("; crashed)" if ep.crashed else ")"))
    finally:
        if writer is not None:
            writer.close()
    c = assistant.coefficients()
    if c is not None:
        say("coefficients after the drives: " + ", ".join(f"{n} = {v:.3f}" for n, v in zip(COEFFICIENTS, c.tolist()))
            + (f"; lambda-hat {assistant.lam_hat:.2f}" if o.estimate_lam else ""))
    from torchstack.drive.pilot.session import engagement_line
    s_line = engagement_line(assistant.model, assistant.params, assistant.theta_meta[0], sc.driver_sigma(k))
    if s_line is not None:  # s_0 adapted on her rows, s_1.. the meta model's (SPEC 17)
        say(s_line)
    fig = os.path.join(out, f"{stem}.type{k + 1}.online.png")
    if parallel.is_writer and sc.traffic:  # the vehicles move: a frame per step of the last drive
        from torchstack.plots import save_drive_strip
        save_drive_strip(fig, sc, trajectories[-1], titles[-1])
    elif parallel.is_writer:
        save_trajectory_figure(fig, sc, trajectories[-4:], titles[-4:])
    if args.profile:
        say(f"profile: {args.profile}")
    say(f"figure: {fig}")
    return 0


def adapt_to_drives(args, ck, config, device):
    """--drives FILE: the meta model adapted to her recorded drives alone (SPEC 12's loss on her rows, each
    against the plan it was answered under; SPEC 16), saved; her coefficients beside the meta model's (a
    simulated twin's, --type, too, and a drive of the twin with the adapted model)."""
    import math
    from dataclasses import replace

    from torchstack.checkpoint import load_recording, model_checkpoint, save_atomic
    from torchstack.drive.pilot.session import coefficient_lines, meta_digest
    from torchstack.game.layouts import Road
    from torchstack.game.scenario import build_tables
    from torchstack.learn.models import driver_model, params_to
    from torchstack.learn.rows import adapt_online, online_loss
    sc = config.scenario
    for name in ("profile", "logdir", "video", "trees", "seed"):
        if getattr(args, name) is not None:
            raise UsageError(f"--{name} does not apply to adaptation from recorded drives (--drives FILE)")
    if args.sim != "grid":
        raise UsageError("--drives FILE: adaptation from recorded drives runs on the grid (drop --sim highway)")
    for name, val in (("--iters", args.iters), ("--alpha", args.alpha)):
        if val is not None and not (val >= 0 if name == "--iters" else val > 0):
            raise UsageError(f"{name} {val}: out of range")
    twin = parse_type(args.type, sc.num_types) if args.type is not None else None
    if args.drives.isdigit() and not os.path.exists(args.drives):
        raise UsageError(f"--drives {args.drives}: a number of drives needs --online (without it, --drives names a "
                         "recording: drive.py --record FILE)")
    tables = build_tables(sc).to(device)
    rec = load_recording(args.drives, tables)
    if not len(rec):
        raise UsageError(f"recording {args.drives!r} holds no rows yet")
    model, p_meta = driver_model(ck["model"], tables, config.train), params_to(ck["params"], device)
    o, steps = config.online, args.iters if args.iters is not None else config.adapt.iterations
    rows, road = rec.loss_rows(device), Road(tables) if sc.traffic else None
    theta_meta = (p_meta, torch.tensor(math.log(sc.lam), device=device))
    starts = [None]  # the meta parameters; also where her drives left them, if learned from this meta model
    if rec.drives[-1]["meta"] == meta_digest(ck):
        starts.append(rec.assistant_state(device)["theta"])
    fits = [adapt_online(model, tables, theta_meta, rows, steps, o.prior, start=s, with_lam=o.estimate_lam,
                         alpha=args.alpha or config.adapt.alpha, road=road) for s in starts]
    losses = [float(online_loss(model, tables, th, *rows, anchor=theta_meta, prior=o.prior, road=road)) for th in fits]
    theta = fits[losses.index(min(losses))]  # the loss is not convex: the better of the two
    out = writable_dir(args.out or os.path.dirname(os.path.abspath(args.ckpt)), "output folder")
    name = os.path.splitext(os.path.basename(args.drives))[0]
    path = os.path.join(out, f"{os.path.splitext(os.path.basename(args.ckpt))[0]}.{name}.adapted.pt")
    extra = {} if twin is None else {"driver_type": twin + 1}
    save_atomic(model_checkpoint("adapted", config, model, theta[0], source=os.path.abspath(args.ckpt),
                                 drives=os.path.abspath(args.drives), **extra), path)
    per_row = [float(online_loss(model, tables, th, *rows, road=road)) / len(rec) for th in (theta_meta, theta)]
    print(f"{model.kind} model adapted to {len(rec)} rows of {len(rec.drives)} recorded drives ({args.drives}) by "
          f"SPEC 12's loss, {steps} steps, prior {o.prior:g}; her loss per row: meta {per_row[0]:.3f}, adapted "
          f"{per_row[1]:.3f}" + (f"; lambda-hat {math.exp(float(theta[1])):.2f}" if o.estimate_lam else ""))
    for line in coefficient_lines(model, theta[0], p_meta, tables, twin):
        print(line)
    if twin is not None:  # her twin driven with the adapted model from her start
        from torchstack.drive.online.assistant import OnlineAssistant
        from torchstack.drive.planning.starts import start_of
        from torchstack.game.scenario import state_of
        from torchstack.game.solver import LeaderSolverOptions
        start = parse_state(args.start or ",".join(map(str, start_of(sc, twin) or (0, 0, 0))), sc)
        plain = replace(o, explore="none", steps=1, prior=1e-9)  # plans with the adapted model, learns nothing more
        ep = OnlineAssistant(tables, model, theta[0], plain, config.adapt, config.plan,
                             LeaderSolverOptions.from_config(config.solver), road=road).drive(twin, start)
        print(f"her twin (type {twin + 1}) from {list(state_of(sc, start))} with the adapted model: reached goal: "
              f"{'yes' if ep.reached else 'no'}; " + ("crashed; " if ep.crashed else "") + f"steps: {ep.steps}; "
              f"accumulated reward {ep.total_reward:.3f}")
    print(f"adapted utility: {path}")
    return 0


def coefficient_report(tables, model, params, p_meta, k) -> str:
    """The adapted coefficients beside the type's true ones (where she has any) and the meta ones,
    the nearest type, and the size of the residual model's r."""
    from torchstack.drive.pilot.session import engagement_line
    from torchstack.game.scenario import COEFFICIENTS
    from torchstack.learn.features import nearest_type, true_coefficients
    w, w_meta = model.coefficients(params), model.coefficients(p_meta)
    driver = tables.config.driver_types[k]
    if driver.has_coefficients:
        true = true_coefficients(tables)[k].tolist()
        lines = ["coefficients (adapted, true, meta):"]
        lines += [f"  {name} = {a:.3f} (true {t:g}; meta {m:.3f})"
                  for name, a, t, m in zip(COEFFICIENTS, w.tolist(), true, w_meta.tolist())]
    else:
        lines = [f"coefficients (adapted, meta): she is given by her utility table ({driver.utility}) and has no "
                 "true coefficients (an out-of-family driver)"]
        lines += [f"  {name} = {a:.3f} (meta {m:.3f})" for name, a, m in zip(COEFFICIENTS, w.tolist(), w_meta.tolist())]
    now, meta = model.describe(params), model.describe(p_meta)
    if "residual/rms" in now:  # the residual model's r
        lines.append(f"residual r: rms {now['residual/rms']:.3f} (meta {meta['residual/rms']:.3f}), largest |r| "
                     f"{now['residual/max']:.3f}")
    s_line = engagement_line(model, params, p_meta, tables.config.driver_sigma(k))
    if s_line is not None:  # her engagement s_t beside her sigma (SPEC 17)
        lines.append(s_line)
    near = nearest_type(w, tables)
    if near is not None:
        lines.append(f"nearest driver type: {near + 1} ({tables.config.driver_types[near].name})"
                     + ("" if near == k else f"; adapted to type {k + 1}"))
    return "\n".join(lines)


if __name__ == "__main__":
    run_main("adapt.py", main)
