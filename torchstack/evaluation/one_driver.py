"""One driver (``adapt.py``): the meta model adapted to her and her drive, her drives learned from as she
drives, or the meta model adapted to her recorded drives alone; each with its report.

* :func:`adapted_drive` -- Alg. 3 on her trees (the adapted checkpoint to save), the guarded plan choice where
  one plan serves the drive, and Alg. 4 in a world from her start.
* :func:`online_drives` -- ``--online``: D drives in a row in a world, the model adapted to her rows after
  every step (SPEC 12), beside the oracle's drive from the same start.
* :func:`recorded_adaptation` -- ``--drives FILE``: SPEC 12's loss on her recorded rows alone (SPEC 16).

The reports are lines handed to ``say`` (the shell prints them on the writing process only).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace

import torch

from ..checkpoint import model_checkpoint
from ..config import goal_text
from ..drive.online import OnlineAssistant, OnlineEpisode
from ..drive.pilot import coefficient_lines, engagement_line, meta_digest, online_assistant
from ..drive.planning import PlanAssistant, Plans, drive, guarded_plan, planner_of
from ..game.distributed import LOCAL
from ..game.layouts import Road
from ..game.scenario import COEFFICIENTS, action_name, build_tables, state_of
from ..game.solver import LeaderSolverOptions
from ..learn.adaptation import adapt_parameters
from ..learn.features import nearest_type, true_coefficients
from ..learn.models import driver_model, model_of, params_to
from ..learn.rows import adapt_online, online_loss
from ..training import training_pool
from ..worlds import world_title


@dataclass
class AdaptedDrive:
    """:func:`adapted_drive`'s result."""

    params: object
    """The adapted parameters."""
    checkpoint: dict
    """The adapted checkpoint to save (with the guarded plan's model where it is not the adapted one)."""
    kappa: float | None
    """How far along the way from the meta to the adapted model the plan's model is (None: no choice made)."""
    values: list | None
    episode: object


def with_adaptation(config, model: str, iters: int | None = None, trees: int | None = None,
                    alpha: float | None = None):
    """``config`` with Alg. 3's iterations C, trees K and the step size of the driver ``model`` (its
    ``adapt_key``) where given, validated."""
    from ..learn.models import model_class
    step, ad = model_class(model).adapt_key, config.adapt
    ad = replace(ad, iterations=iters if iters is not None else ad.iterations, trees=trees or ad.trees,
                 **{step: alpha or getattr(ad, step)})
    return replace(config, adapt=ad).validate()


def adapted_drive(ck: dict, config, world, k: int, start: int, seed: int, records, parallel=LOCAL, device="cpu",
                  source: str | None = None, frames: bool = False) -> AdaptedDrive:
    """The meta model of ``ck`` adapted to driver ``k`` (0-based) on her trees in ``records`` (Alg. 3, seeded), and
    her drive from flat ``start`` in ``world`` under the adapted scheme (Alg. 4; ``frames``: the world's pictures)."""
    solver = LeaderSolverOptions.from_config(config.solver)
    pool = training_pool(config, records).of_type(k)
    tables = build_tables(config.scenario).to(device)
    model = model_of(config, tables)  # her trees may be drawn among traffic (SPEC 14)
    here = model.on(world.tables)
    p_meta = params_to(ck["params"], device)
    params = adapt_parameters(model, p_meta, pool.to(device), config.adapt, torch.Generator().manual_seed(seed),
                              solver, parallel=parallel)
    kappa, values, plan_params = None, None, params
    if config.adapt.plan_choice == "guarded" and world.static:  # one plan serves the drive: which model's
        kappa, plan_params, values = guarded_plan(world.tables, here, p_meta, params, k, world.config, solver, parallel)
    extra = {} if kappa is None else {"plan_kappa": kappa}
    if kappa is not None and kappa < 1:  # what the planner uses for her: the chosen model's utility and decisions
        extra.update(plan_utility=model.utility(plan_params).detach().cpu(),
                     plan_sigma=torch.tensor([float(s) for s in model.sigma(plan_params)]))
    ck_out = model_checkpoint("adapted", config, model, params, driver_type=k + 1, source=source, adapt_seed=seed,
                              **extra)
    plans = Plans.of(planner_of("adapted", world.tables, k, here, plan_params), k, world, config, parallel, local=True)
    ep = drive(world, PlanAssistant(plans), k, start, seed, config.step_limit, frames=frames)
    return AdaptedDrive(params, ck_out, kappa, values, ep)


def report_adapted(say, config, world, k: int, ck: dict, result: AdaptedDrive, device="cpu") -> None:
    """What ``adapt.py`` prints of an adapted drive: the model, her coefficients, the plan choice, the drive."""
    sc, ad = config.scenario, config.adapt
    tables = build_tables(sc).to(device)
    model = driver_model(ck["model"], tables, config.train)
    say(f"{sc.driver_types[k].name}, {model.kind} model adapted with C={ad.iterations}, K={ad.trees}, "
        f"alpha={getattr(ad, model.adapt_key)}; goal {goal_text(sc.goal)} ({sc.goal_reward} goal reward)")
    if model.learns_coefficients:
        say(coefficient_report(tables, model, result.params, params_to(ck["params"], device), k))
    if result.kappa is not None:
        say(f"plan: the model {result.kappa:g} of the way from the meta model to the adapted one (adapt.plan_choice = "
            f"guarded; what the adapted model expects of each candidate's plan from kappa = 0 to 1, mean over every "
            f"start: {' / '.join(f'{float(v):.3f}' for v in result.values)})")
    ep = result.episode
    trajectory(say, sc, ep, not world.exact)
    say(f"reached goal: {'yes' if ep.reached else 'no'}; " + ("crashed; " if ep.crashed else "")
        + f"steps: {ep.steps}; "
        f"driver's accumulated reward: {ep.total_reward:.3f}")
    if not model.learns_coefficients and not ep.reached:
        say("why: the tabular model's per-(x, a) offsets are invisible to the data and steer the planner "
            "(docs/results.md); the default driver model learns what the data identify: python train.py")


def trajectory(say, sc, ep, mismatch: bool) -> None:
    """The drive step by step: state, both actions, her reward (and the world's mismatch where it is not the game)."""
    say(f"{'step':>4}  {'state [p,y,v]':<14} {'planner':<11} {'driver':<11} reward"
        + ("   mismatch" if mismatch else ""))
    for i, s in enumerate(ep.states):
        if i < ep.steps:
            say(f"{i:>4}  {str(list(state_of(sc, s))):<14} {action_name(ep.leader_actions[i]):<11} "
                f"{action_name(ep.driver_actions[i]):<11} {ep.rewards[i]:+.3f}"
                + (f"   {', '.join(ep.mismatch[i]) or '-'}" if mismatch else ""))
        else:
            say(f"{i:>4}  {str(list(state_of(sc, s))):<14}")


def mismatch_line(world, ep) -> str:
    """How many of a drive's steps the world did otherwise than the game predicted, and its seconds."""
    return (f"{world_title(world.name)}: {sum(bool(m) for m in ep.mismatch)} of {ep.steps} steps differ from the "
            f"game's prediction; {ep.seconds:.2f} s for the drive")


def coefficient_report(tables, model, params, p_meta, k) -> str:
    """The adapted coefficients beside the type's true ones (where she has any) and the meta ones,
    the nearest type, and the size of the residual model's r."""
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


def online_assistant_in(world, ck: dict, config, parallel=LOCAL, **state) -> OnlineAssistant:
    """The online assistant (SPEC 12) of the meta checkpoint ``ck`` in ``world`` (its tables and its road), going on
    from ``state`` (a profile's or a recording's: her rows, their plans, her parameters)."""
    return online_assistant(config, ck, world.tables, state, parallel, road=world.road)


def online_session(say, world, ck: dict, config, k: int, profile: str | None, source: str, parallel=LOCAL) -> tuple:
    """``(assistant, keep)``: the online assistant of ``ck`` for driver ``k`` in ``world``, going on from her
    ``profile`` where it exists (checked: her type, the model, the scenario), and ``keep()`` which writes the
    profile (on the writing process; None without one); its first line told to ``say``."""
    from ..checkpoint import load_profile, save_profile
    from ..cli import UsageError, writable_dir
    sc, o = config.scenario, config.online
    if profile and not world.road.steps_shared:
        raise UsageError(f"--profile among {world_title(world.name)}'s cars is not built: her rows' plans are made "
                         "on each step's abstraction of the cars, which a profile does not keep; drive without "
                         "--profile")
    prof = {}
    if profile and os.path.exists(profile):
        prof = load_profile(profile, driver_model(ck["model"], world.tables, config.train), world.tables, driver_type=k)
        prof.pop("driver_type")
    elif profile:
        writable_dir(os.path.dirname(os.path.abspath(profile)), "profile folder")
    assistant = online_assistant_in(world, ck, config, parallel, **prof)
    say(f"{sc.driver_types[k].name}, {assistant.model.kind} model learning online from her drives (explore = "
        f"{o.explore}" + (f", weight {o.weight:g}" if o.explore == "info" else f", epsilon {o.epsilon:g}"
                          if o.explore == "epsilon" else "") + (", lambda estimated" if o.estimate_lam else "")
        + (f"; profile {profile}: {assistant.drives} earlier drives, {len(assistant.rows)} rows" if prof else "")
        + f"); goal {goal_text(sc.goal)} ({sc.goal_reward} goal reward)")
    keep = (lambda: save_profile(profile, assistant, k, source=source)) if profile and parallel.is_writer else None
    return assistant, keep


def online_drives(say, assistant: OnlineAssistant, config, world, k: int, start: int, seed: int, drives: int,
                  parallel=LOCAL, writer=None, after_drive=None) -> list:
    """``drives`` drives in a row of driver ``k`` from flat ``start`` in ``world`` with the online ``assistant``
    (drive d seeded ``seed + d``), each printed step by step beside the oracle's drive from the same start (her
    own utility as the planner's model); ``writer``: TensorBoard; ``after_drive()``: after each (the profile).
    Returns the episodes."""
    o, sc = config.online, config.scenario
    oracle = Plans.of(planner_of("oracle", world.tables, k), k, world, config, parallel)
    gen = torch.Generator().manual_seed(seed)
    out = []
    for d in range(drives):
        ref = drive(world, PlanAssistant(oracle), k, start, seed + d, config.step_limit)
        ep = drive(world, assistant, k, start, seed + d, config.step_limit, config.plan.driver_action, gen,
                   episode=OnlineEpisode)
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
        regret = ref.total_reward - ep.total_reward
        say(f"reached goal: {'yes' if ep.reached else 'no'}; " + ("crashed; " if ep.crashed else "")
            + f"steps: {ep.steps}; explored steps: {sum(ep.explored)}; "
            f"driver's accumulated reward: {ep.total_reward:.3f} (oracle {ref.total_reward:.3f}, regret "
            f"{regret:.3f})" + ("" if world.exact else f"; {world_title(world.name)}: "
                                f"{sum(bool(m) for m in ep.mismatch)} of {ep.steps} steps differ from the game's "
                                f"prediction, {ep.seconds:.2f} s"))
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
        if after_drive is not None:
            after_drive()
        out.append(ep)
    c = assistant.coefficients()
    if c is not None:
        say("coefficients after the drives: " + ", ".join(f"{n} = {v:.3f}" for n, v in zip(COEFFICIENTS, c.tolist()))
            + (f"; lambda-hat {assistant.lam_hat:.2f}" if o.estimate_lam else ""))
    s_line = engagement_line(assistant.model, assistant.params, assistant.theta_meta[0], sc.driver_sigma(k))
    if s_line is not None:  # s_0 adapted on her rows, s_1.. the meta model's (SPEC 17)
        say(s_line)
    return out


def recorded_adaptation(say, ck: dict, config, rec, path: str, source: str, twin: int | None = None,
                        iters: int | None = None, alpha: float | None = None, start: int = 0, device="cpu") -> dict:
    """The meta model of ``ck`` adapted to her recorded drives ``rec`` alone (SPEC 12's loss on her rows, each against
    the plan it was answered under; SPEC 16), from the meta parameters and, where her drives were learned from
    this meta model, from where they left it (the better of the two); her coefficients beside the meta model's (a
    simulated ``twin``'s, 0-based, too, and the twin's drive with the adapted model from flat ``start``). Returns
    the adapted checkpoint to save."""
    sc = config.scenario
    tables = build_tables(sc).to(device)
    model, p_meta = driver_model(ck["model"], tables, config.train), params_to(ck["params"], device)
    o, steps = config.online, iters if iters is not None else config.adapt.iterations
    rows, road = rec.loss_rows(device), Road(tables) if sc.traffic else None
    theta_meta = (p_meta, torch.tensor(math.log(sc.lam), device=device))
    starts = [None]  # the meta parameters; also where her drives left them, if learned from this meta model
    if rec.drives[-1]["meta"] == meta_digest(ck):
        starts.append(rec.assistant_state(device)["theta"])
    fits = [adapt_online(model, tables, theta_meta, rows, steps, o.prior, start=s, with_lam=o.estimate_lam,
                         alpha=alpha or config.adapt.alpha, road=road) for s in starts]
    losses = [float(online_loss(model, tables, th, *rows, anchor=theta_meta, prior=o.prior, road=road)) for th in fits]
    theta = fits[losses.index(min(losses))]  # the loss is not convex: the better of the two
    extra = {} if twin is None else {"driver_type": twin + 1}
    ck_out = model_checkpoint("adapted", config, model, theta[0], source=os.path.abspath(source),
                              drives=os.path.abspath(path), **extra)
    per_row = [float(online_loss(model, tables, th, *rows, road=road)) / len(rec) for th in (theta_meta, theta)]
    say(f"{model.kind} model adapted to {len(rec)} rows of {len(rec.drives)} recorded drives ({path}) by "
        f"SPEC 12's loss, {steps} steps, prior {o.prior:g}; her loss per row: meta {per_row[0]:.3f}, adapted "
        f"{per_row[1]:.3f}" + (f"; lambda-hat {math.exp(float(theta[1])):.2f}" if o.estimate_lam else ""))
    for line in coefficient_lines(model, theta[0], p_meta, tables, twin):
        say(line)
    if twin is not None:  # her twin driven with the adapted model from her start
        plain = replace(o, explore="none", steps=1, prior=1e-9)  # plans with the adapted model, learns nothing more
        ep = OnlineAssistant(tables, model, theta[0], plain, config.adapt, config.plan,
                             LeaderSolverOptions.from_config(config.solver), road=road).drive(twin, start)
        say(f"her twin (type {twin + 1}) from {list(state_of(sc, start))} with the adapted model: reached goal: "
            f"{'yes' if ep.reached else 'no'}; " + ("crashed; " if ep.crashed else "") + f"steps: {ep.steps}; "
            f"accumulated reward {ep.total_reward:.3f}")
    return ck_out


def adapt_and_drive(say, ck: dict, config, world, k: int, start: int, seed: int, records, out: str, stem: str,
                    ckpt: str, video: str | None = None, parallel=LOCAL, device="cpu") -> AdaptedDrive:
    """``adapt.py --type K``: the meta model of ``ck`` adapted to type ``k`` (0-based) on her trees of ``records``
    (Alg. 3) and her drive from ``start`` in ``world`` (Alg. 4), reported to ``say``; the adapted checkpoint
    ``OUT/STEM.typeK.adapted.pt``, the figure ``OUT/STEM.typeK.trajectory.png`` and, with ``video`` (a folder),
    the drive as ``STEM.typeK.WORLD.mp4`` there. Only the writing process (``parallel``) writes."""
    from ..checkpoint import save_atomic
    from ..plots import save_video
    r = adapted_drive(ck, config, world, k, start, seed, records, parallel, device, ckpt, frames=bool(video))
    adapted_path = os.path.join(out, f"{stem}.type{k + 1}.adapted.pt")
    if parallel.is_writer:
        save_atomic(r.checkpoint, adapted_path)
    report_adapted(say, config, world, k, ck, r, device)
    fig = os.path.join(out, f"{stem}.type{k + 1}.trajectory.png")
    if parallel.is_writer:
        drive_figure(fig, config.scenario, k, start, r)
    say(f"adapted utility: {adapted_path}")
    say(f"figure: {fig}")
    if not world.exact:
        say(mismatch_line(world, r.episode))
    if video and parallel.is_writer:
        path = os.path.join(video, f"{stem}.type{k + 1}.{world.name}.mp4")
        save_video(r.episode.frames, path)
        say(f"video: {path}")
    return r


def learn_online_and_drive(say, world, ck: dict, config, k: int, start: int, seed: int, drives: int, out: str,
                           stem: str, ckpt: str, profile: str | None = None, logdir: str | None = None,
                           parallel=LOCAL) -> list:
    """``adapt.py --type K --online``: type ``k`` (0-based) drives ``drives`` times from ``start`` in ``world``, the
    assistant learning from her rows as it goes (:func:`online_session`, :func:`online_drives`; her ``profile`` read
    and written, the coefficients and regret logged to TensorBoard under ``logdir``), reported to ``say``; the figure
    ``OUT/STEM.typeK.online.png``. Only the writing process (``parallel``) writes. Returns her episodes."""
    assistant, keep = online_session(say, world, ck, config, k, profile, ckpt, parallel)
    writer = None
    if logdir and parallel.is_writer:
        from torch.utils.tensorboard import SummaryWriter
        writer = SummaryWriter(logdir)
    try:
        eps = online_drives(say, assistant, config, world, k, start, seed, drives, parallel, writer, keep)
    finally:
        if writer is not None:
            writer.close()
    fig = os.path.join(out, f"{stem}.type{k + 1}.online.png")
    if parallel.is_writer:
        online_figure(fig, config.scenario, k, eps, assistant.drives - len(eps) + 1)
    if profile:
        say(f"profile: {profile}")
    say(f"figure: {fig}")
    return eps


def drive_figure(path: str, sc, k: int, start: int, result: AdaptedDrive) -> None:
    """The adapted drive's figure (among traffic the vehicles move: a frame per step)."""
    from ..plots import save_drive_strip, save_trajectory_figure
    ep, kappa = result.episode, result.kappa
    caption = (f"type {k + 1}, {'adapted utility' if kappa in (None, 1.0) else f'guarded plan (kappa {kappa:g})'}, "
               f"start {list(state_of(sc, start))}: "
               f"{'reached' if ep.reached else 'crashed before' if ep.crashed else 'did not reach'} the goal "
               f"in {ep.steps} steps")
    if sc.traffic:
        save_drive_strip(path, sc, ep.states, caption, crash=ep.crash)
    else:
        save_trajectory_figure(path, sc, [ep.states], [caption], [ep.crash])


def online_figure(path: str, sc, k: int, episodes: list, first: int) -> None:
    """The online drives' figure (the last four; among traffic a frame per step of the last), the first of them her
    drive number ``first``."""
    from ..plots import save_drive_strip, save_trajectory_figure
    titles = [f"type {k + 1}, online, drive {first + i}: {'reached' if ep.reached else 'did not reach'} the goal in "
              f"{ep.steps} steps ({sum(ep.explored)} explored" + ("; crashed)" if ep.crashed else ")")
              for i, ep in enumerate(episodes)]
    if sc.traffic:
        save_drive_strip(path, sc, episodes[-1].states, titles[-1], crash=episodes[-1].crash)
    else:
        save_trajectory_figure(path, sc, [e.states for e in episodes][-4:], titles[-4:],
                               [e.crash for e in episodes][-4:])


def adapt_to_recording(say, ck: dict, config, ckpt: str, drives: str, out: str, twin: int | None = None,
                       start: str | None = None, iters: int | None = None, alpha: float | None = None,
                       device="cpu") -> str:
    """``adapt.py --drives FILE``: :func:`recorded_adaptation` of the recording ``drives`` (checked: it exists and
    holds rows), the adapted checkpoint written in the folder ``out``; ``start``: the twin's start ``p,y,v`` (default
    hers). Returns the checkpoint's path."""
    from ..checkpoint import load_recording, save_atomic
    from ..cli import UsageError, parse_state, writable_dir
    from ..drive.planning import start_of
    sc = config.scenario
    if drives.isdigit() and not os.path.exists(drives):
        raise UsageError(f"--drives {drives}: a number of drives needs --online (without it, --drives names a "
                         "recording: drive.py --record FILE)")
    rec = load_recording(drives, build_tables(sc).to(device))
    if not len(rec):
        raise UsageError(f"recording {drives!r} holds no rows yet")
    out = writable_dir(out, "output folder")
    at = 0 if twin is None else parse_state(start or ",".join(map(str, start_of(sc, twin) or (0, 0, 0))), sc)
    ck_out = recorded_adaptation(say, ck, config, rec, drives, ckpt, twin, iters, alpha, at, device)
    name = os.path.splitext(os.path.basename(drives))[0]
    path = os.path.join(out, f"{os.path.splitext(os.path.basename(ckpt))[0]}.{name}.adapted.pt")
    save_atomic(ck_out, path)
    return path
