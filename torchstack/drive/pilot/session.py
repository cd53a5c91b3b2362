"""A person's drives with a meta checkpoint's assistant (SPEC 16): the online assistant of a checkpoint and
the report of her coefficients (``drive.py``, ``adapt.py --drives``). The recording's format is
:mod:`torchstack.drive.pilot.recording`'s, the drive :mod:`torchstack.drive.pilot.person`'s; reading and
writing the files is the shell's (:mod:`torchstack.checkpoint`)."""
from __future__ import annotations

from ...config import goal_text
from ...game.distributed import LOCAL
from ...game.scenario import COEFFICIENTS
from ...game.solver import LeaderSolverOptions
from ...learn.models import driver_model, params_to
from ..online.assistant import OnlineAssistant
from .person import params_digest

REALTIME_PERIOD_S = 1.0
"""A game step is one second (highway-env's policy period, SPEC 15; SUMO's game step): ``drive.py --realtime``'s
period."""


def online_assistant(config, ck: dict, tables, state: dict | None = None, parallel=None, model=None,
                     road=None) -> OnlineAssistant:
    """The online assistant (SPEC 12) of a meta checkpoint ``ck`` on ``tables`` (of ``config``'s scenario), going
    on from ``state`` (a profile's or a recording's: her rows, their plans, her parameters; default: none yet);
    ``road``: the road it drives among traffic on (default: the scenario's)."""
    model = model or driver_model(ck["model"], tables, config.train)
    return OnlineAssistant(tables, model, params_to(ck["params"], tables.next_state.device), config.online,
                           config.adapt, config.plan, LeaderSolverOptions.from_config(config.solver),
                           parallel=parallel or LOCAL, road=road, **(state or {}))


def meta_digest(ck: dict) -> str:
    return params_digest(ck["model"], ck["params"])


def coefficient_lines(model, params, params_meta, tables, twin: int | None = None) -> list[str]:
    """Her coefficients beside the meta model's (and, for a simulated twin, 0-based, her true ones)."""
    if not model.learns_coefficients:
        return ["coefficients: the tabular model has none (its utility table is adapted whole)"]
    from ...learn.features import true_coefficients
    w, w_meta = model.coefficients(params).tolist(), model.coefficients(params_meta).tolist()
    true = None
    if twin is not None and tables.config.driver_types[twin].has_coefficients:
        true = true_coefficients(tables)[twin].tolist()
    lines = ["coefficients (hers, adapted; meta" + ("; her twin's true):" if true else "):")]
    for i, name in enumerate(COEFFICIENTS):
        lines.append(f"  {name} = {w[i]:.3f} (meta {w_meta[i]:.3f}" + (f"; true {true[i]:g})" if true else ")"))
    s_line = engagement_line(model, params, params_meta, None if twin is None else tables.config.driver_sigma(twin))
    return lines if s_line is None else lines + [s_line]


def engagement_line(model, params, params_meta, sigma=None) -> str | None:
    """Her engagement s_t, adapted, beside her decision indicator ``sigma`` (where known) and the meta model's
    (SPEC 17); None where the model keeps s at the scenario's sigma."""
    s_hat, s_meta = model.engagement(params), model.engagement(params_meta)
    if s_hat is None:
        return None
    head = "engagement s_t (adapted; her sigma; meta): " if sigma is not None else "engagement s_t (adapted; meta): "
    marks = [f"{int(b)}; " for b in sigma] if sigma is not None else [""] * len(s_hat)
    return head + ", ".join(f"t{t} {a:.2f} ({b}{m:.2f})" for t, (a, b, m)
                            in enumerate(zip(s_hat.tolist(), marks, s_meta.tolist())))


def run_person_drive(drive, say, keys=None, window=None, step_time: float | None = None, record=None,
                     source: str | None = None, meta: str = "", twin: int | None = None,
                     realtime: float | None = None) -> int:
    """A person's drive (a :class:`~torchstack.drive.pilot.person.PersonDrive`) a step at a time: the announcement,
    her key (from ``window``, or the next of ``keys``, a key file's actions), the step, the adaptation, the next
    frame; every row told to ``say`` and kept in ``record`` (``(recording, save)``: a
    :class:`~torchstack.drive.pilot.recording.Recording` and the function that writes it, after every step).
    ``realtime``: a step every so many seconds from the last, with her last key in it (keep if none), the next
    plan made within the period (where it takes longer, the step follows at once: counted). Returns the exit
    status (130 after Ctrl-C, her rows kept)."""
    import time

    from ...game.scenario import action_name, state_of
    from ...learn.features import true_coefficients
    from .window import frame_of
    a, sc = drive.assistant, drive.assistant.tables.config
    rec, save = record if record is not None else (None, None)
    meta_w = a.model.coefficients(a.theta_meta[0]).tolist() if a.model.learns_coefficients else None
    true_w = None if twin is None or not sc.driver_types[twin].has_coefficients \
        else true_coefficients(a.tables)[twin].tolist()
    number = drive.index if rec is None else rec.begin(drive.x, source, meta, a.model.kind, twin, step_time)
    drive.index = number
    frame = lambda: frame_of(drive, meta_w, true_w, step_time)  # noqa: E731
    say(f"drive {number} of this driver" + ("" if twin is None else f" (simulated twin: type {twin + 1})")
        + f", {a.model.kind} model learning from her keys; start {list(state_of(sc, drive.x))}, "
        f"goal {goal_text(sc.goal)}")
    say(f"{'step':>4}  {'state [p,y,v]':<14} {'assistant':<11} {'her action':<11} {'explored':<8} coefficients")
    if window is not None:
        window.show(frame())
    code, latency, used, late = 0, [], 0, 0
    period_end = None if realtime is None else time.monotonic() + realtime
    try:
        while not drive.over:
            turn = drive.turn()
            if period_end is not None:
                late += time.monotonic() > period_end  # the plan took longer than the period
            if keys is not None:
                if used == len(keys):
                    drive.stop("script")
                    break
                wait = (step_time or 0.0) if period_end is None else max(0.0, period_end - time.monotonic())
                if window is None and period_end is not None:
                    time.sleep(wait)  # a real-time step without a window: the period still runs
                elif window is not None and not window.pause(wait):
                    drive.stop("quit")
                    break
                kind, b = "key", keys[used]
                used += 1
            elif period_end is not None:
                kind, b = window.latest_key(period_end)
                if kind == "quit":
                    drive.stop("quit")
                    break
            else:
                kind, b = window.wait_key(step_time)
                if kind == "quit":
                    drive.stop("quit")
                    break
            t0 = time.perf_counter()
            if period_end is not None:
                period_end = max(period_end, time.monotonic()) + realtime  # the next step's period starts now
            row = drive.answer(b, timed_out=kind == "timeout")
            shown = frame()  # the next announcement is planned here
            if window is not None:
                window.show(shown)
            latency.append(time.perf_counter() - t0)
            c = row.coefficients
            say(f"{row.step:>4}  {str(list(state_of(sc, row.state))):<14} {action_name(turn.a):<11} "
                f"{action_name(b) + (' (time)' if kind == 'timeout' else ''):<11} "
                f"{'yes' if row.explored else 'no':<8} " + ("-" if c is None else " ".join(f"{v:.2f}" for v in c)))
            if rec is not None:
                rec.add(row, a.theta)
                save(rec)
    except KeyboardInterrupt:
        drive.stop("quit")
        code = 130
    ep = drive.finish()
    if rec is not None:
        rec.end(drive.outcome, a.theta)
        save(rec)
    say(f"{ep.steps:>4}  {str(list(state_of(sc, ep.states[-1]))):<14}")
    if keys is not None and used < len(keys):
        say(f"note: {len(keys) - used} of the {len(keys)} keys were not played (the drive ended first)")
    say(f"reached goal: {'yes' if ep.reached else 'no'}; " + ("crashed; " if ep.crashed else "")
        + f"steps: {ep.steps}; ended: {drive.outcome}"
        + ("" if twin is None else f"; her twin's accumulated reward: {ep.total_reward:.3f}"))
    for line in coefficient_lines(a.model, a.params, a.theta_meta[0], a.tables, twin):
        say(line)
    if latency:
        ms = sorted(1000 * t for t in latency)
        say(f"key to next frame: median {ms[len(ms) // 2]:.0f} ms, slowest {ms[-1]:.0f} ms over {len(ms)} steps")
    if realtime is not None:
        say(f"real time: a step every {realtime:g} s; {late} of {ep.steps} steps' plans took longer than the period")
    if window is not None and code == 0:
        window.show(frame())
        if keys is None:
            window.wait_key(None, any_key=True)
        else:
            window.pause(step_time or 0.0)
    return code
