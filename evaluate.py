#!/usr/bin/env python3
"""Reproduce the paper's evaluation from a meta checkpoint (SPEC 8-9, paper Sec. 5).

``python evaluate.py --ckpt checkpoints/meta.pt`` adapts the meta utility to each driver type,
drives each type by receding horizon under every scheme (adapted, meta, driver-only, oracle,
scratch), runs the paper's forced-deviation cases, and writes results.json, results.md and
figures to --out. Under ``adapt.plan_choice = "guarded"`` (the default; issue 29) the adapted scheme
announces, of the plans of the models between the meta and the adapted one, the one the adapted model
expects most of (results.json: ``plan_choice``); ``--set adapt.plan_choice=adapted`` plans with the
adapted model always.
"""
import json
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
from torchstack.drive.planning.starts import SCHEMES  # noqa: E402


def parse_args(argv=None):
    p = Parser(prog="evaluate.py", description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", required=True, help="meta checkpoint written by train.py")
    p.add_argument("--types", help="driver types, e.g. 3,5 (default: every type of the checkpoint's scenario)")
    p.add_argument("--schemes", default=",".join(SCHEMES),
                   help=f"comma list of {', '.join(SCHEMES)}, or online (learning from her drives, SPEC 12; "
                        "with --drives); with --sim highway also idm (highway-env's own IDM/MOBIL car, no assistant)")
    p.add_argument("--starts",
                   help="'paper' (each type's start: in the paper, or her 'start' in the config; the default), 'all' "
                        "(every state off the obstacles and the goal; the default with --drives) or a list like "
                        "'0,1,0;2,2,0'")
    p.add_argument("--drives", type=int,
                   help="per type, one driver drives D times in a row, each drive from a start drawn (seeded) from "
                        "--starts, under every scheme (default 20 with --schemes online)")
    p.add_argument("--logdir", help="--drives: TensorBoard folder for the regret and coefficients per drive")
    p.add_argument("--driver", choices=("argmax", "sample"), default="argmax", help="driver's action choice")
    p.add_argument("--episodes", type=int, default=1, help="episodes per case with --driver sample (default 1)")
    p.add_argument("--seed", type=int, help="seed of adaptation and sampling (default: the checkpoint's)")
    p.add_argument("--out", default="results", help="output folder (default results/)")
    p.add_argument("--sweep", action="store_true",
                   help="robustness sweep: force every other driver action once at every step of each baseline drive")
    p.add_argument("--sim", choices=("grid", "highway"), default="grid",
                   help="where the drives run: the game's grid (default) or highway-env (SPEC 15; pip install -e "
                        "'.[highway]'; the assistant plans on the abstraction of each simulator state)")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--offsets-from", metavar="CKPT",
                   help="tabular checkpoint only: take the unidentified per-(x, a) row means of the adapted, meta and "
                        "scratch utilities from this features checkpoint (adapted to each type alike; docs/results.md)")
    add_common_args(p, checkpoint_config=True)
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    torch.set_default_dtype(torch.float64)
    from torchstack.drive.planning.starts import forced_deviations, start_of
    from torchstack.game.scenario import build_tables, state_index, state_of
    from torchstack.game.traffic import collisions

    device = device_of(args.device)
    ck, config = load_meta_checkpoint(args.ckpt, args.config, args.set)
    sc = config.scenario
    if args.types is None:
        types = list(range(sc.num_types))
    else:
        types = [parse_type(t, sc.num_types) for t in args.types.split(",") if t.strip()]
    schemes = [s.strip() for s in args.schemes.split(",") if s.strip()]
    for s in schemes:
        if s not in (*SCHEMES, "online", *(("idm",) if args.sim == "highway" else ())):
            raise UsageError(f"--schemes: unknown scheme {s!r} (choose from {', '.join(SCHEMES)}, online; "
                             "with --sim highway also idm)")
    if args.sim == "highway":
        no = [s for s in schemes if s in ("identifiable",)]
        if no or args.sweep or args.offsets_from:
            what = f"the {no[0]} scheme" if no else "--sweep" if args.sweep else "--offsets-from"
            raise UsageError(f"--sim highway: {what} runs on the grid only (highway-env takes adapted, meta, oracle, "
                             "driver-only, scratch, online and idm)")
        require_highway()
    if args.drives is None and "online" in schemes:
        args.drives = 20
    if args.drives is not None:
        if args.drives < 1:
            raise UsageError(f"--drives {args.drives}: expected a positive number")
        if args.sweep:
            raise UsageError("--sweep drives each start once; it does not go with --drives")
        if "oracle" not in schemes:  # the regret of each drive is against the oracle from the same start
            schemes.append("oracle")
    elif args.logdir:
        raise UsageError("--logdir needs --drives (or --schemes online)")
    if args.starts is None:
        args.starts = "all" if args.drives else "paper"
    ck_f = None
    if args.offsets_from:
        if ck["model"] != "tabular":
            raise UsageError(f"--offsets-from: {args.ckpt} is a {ck['model']} checkpoint; the option is for tabular ones")
        ck_f, _ = load_meta_checkpoint(args.offsets_from, None, [])
        if ck_f["model"] != "features":
            raise UsageError(f"--offsets-from {args.offsets_from}: expected a features checkpoint, got {ck_f['model']}")
        import dataclasses
        if dataclasses.replace(ck_f["config"].scenario, seed=sc.seed) != sc:
            raise UsageError(f"--offsets-from {args.offsets_from}: made for another scenario than {args.ckpt}")
    if args.episodes < 1:
        raise UsageError(f"--episodes {args.episodes}: expected a positive number")
    seed = args.seed if args.seed is not None else sc.seed
    tables = build_tables(sc)
    obstacles = set(map(tuple, sc.obstacles))
    missing = [k + 1 for k in types if start_of(sc, k) is None]
    if args.starts == "paper" and missing:
        raise UsageError(f"--starts paper: type {missing[0]} has no start state in this scenario "
                         f"(set driver_types[{missing[0] - 1}].start in the config, or use --starts all or a list)")
    own_start = {k: state_index(sc, start_of(sc, k)) for k in types if start_of(sc, k) is not None}
    forced_cases = {k: v for k, v in forced_deviations(sc).items() if k in types and not sc.traffic
                    and args.sim == "grid"}
    if args.starts == "paper":
        starts_of = {k: [own_start[k]] for k in types}
    elif args.starts == "all":
        cars = {tuple(c[:2]) for c in sc.traffic}  # no drive starts inside a vehicle, or where every move meets one
        doomed = set(collisions(sc, 0).flatten(1).all(1).nonzero().flatten().tolist()) if sc.traffic else set()
        every = [s for s in range(sc.num_states) if tuple(state_of(sc, s)[:2]) not in obstacles | cars
                 and s != tables.goal_index and s not in doomed]
        starts_of = {k: every for k in types}
    else:
        lst = [parse_state(x, sc) for x in args.starts.split(";") if x.strip()]
        starts_of = {k: lst for k in types}
    out = writable_dir(args.out, "output folder")

    from torchstack.game.distributed import from_environment, shutdown
    parallel = from_environment(device)  # torchrun: each DP stage's states are sharded (docs/performance.md)
    try:
        return evaluate(args, config, ck, ck_f, sc, types, schemes, seed, tables, starts_of, own_start, forced_cases,
                        out, device, parallel)
    finally:
        shutdown(parallel)


def evaluate(args, config, ck, ck_f, sc, types, schemes, seed, tables, starts_of, own_start, forced_cases, out,
             device, parallel):
    """Adaptation, plans and drives of every (type, scheme, start); only rank 0 writes and prints."""
    from torchstack.drive.planning.drives import run_episode, run_traffic_episode
    from torchstack.drive.planning.plans import make_plan, traffic_planner
    from torchstack.game.layouts import Road
    from torchstack.game.scenario import action_name, state_index, state_of
    from torchstack.game.solver import LeaderSolverOptions
    from torchstack.learn.adaptation import adapt_parameters
    from torchstack.learn.meta import predictive_loss, replace_row_means
    from torchstack.learn.models import driver_model, model_of, params_to
    from torchstack.training import held_out, load_or_generate_data, training_pool
    records, _, _ = load_or_generate_data(config, tables, writable_dir(args.data_dir, "data folder"), parallel)
    pool, kept = training_pool(config, records), held_out(config, records).to(device)
    tables = tables.to(device)
    model = model_of(config, tables)  # her trees may be drawn among traffic (SPEC 14)
    p_meta = params_to(ck["params"], device)
    offsets = None if ck_f is None else (driver_model("features", tables, ck_f["config"].train),
                                         params_to(ck_f["params"], device))
    gen = torch.Generator().manual_seed(seed)
    solver = LeaderSolverOptions.from_config(config.solver)
    episodes, forced_runs, sweeps = [], [], []
    road = Road(tables) if sc.traffic else None
    sim = None
    if args.sim == "highway":
        from torchstack.worlds.highway import HighwayAssistant
        sim = HighwayAssistant(config, solver, parallel, device)
    p_adapted = None
    paper_eps, coefficients, cross_entropy, plan_choices = {}, {}, {}, {}
    for k in types:
        mine = pool.of_type(k).to(device)
        models = {}
        if {"adapted", "identifiable"} & set(schemes) or k in forced_cases:
            p_adapted = adapt_parameters(model, p_meta, mine, config.adapt, gen, solver, parallel=parallel)
            models["adapted"] = model.utility(p_adapted)
            if model.kind != "tabular":
                coefficients[k + 1] = {"adapted": model.coefficients(p_adapted).tolist(),
                                       "meta": model.coefficients(p_meta).tolist()}
                if model.engagement(p_meta) is not None:  # her engagement s_t beside her sigma (SPEC 17)
                    coefficients[k + 1]["engagement"] = {"adapted": model.engagement(p_adapted).tolist(),
                                                         "meta": model.engagement(p_meta).tolist(),
                                                         "sigma": list(sc.driver_sigma(k))}
        p_scratch = None
        if "scratch" in schemes:
            p_scratch = adapt_parameters(model, model.uninformed(config.train, sc.seed), mine, config.adapt, gen, solver,
                                         parallel=parallel)
            models["scratch"] = model.utility(p_scratch)
        models["meta"], models["oracle"], models["driver-only"] = model.utility(p_meta), tables.driver_reward[k], None
        if "identifiable" in schemes:
            models["identifiable"] = replace_row_means(tables.driver_reward[k], models["adapted"])
        if offsets is not None:  # the tabular utilities with the structured model's row means (adapted to k)
            f_model, w_meta = offsets
            g_w = f_model.utility(adapt_parameters(f_model, w_meta, mine, config.adapt, gen, solver, parallel=parallel))
            for s in ("adapted", "meta", "scratch"):
                if s in models:
                    models[s] = replace_row_means(models[s], g_w)
        learned = {"adapted": p_adapted if "adapted" in models else None, "meta": p_meta, "scratch": p_scratch}
        rows = kept.of_type(k)
        if len(rows) and model.roads is not None:  # her trees among traffic: each row on its own road and step
            cross_entropy[k + 1] = _road_cross_entropy(model, tables, k, rows, solver, parallel,
                                                       {"adapted": p_adapted if "adapted" in models else None,
                                                        "meta": p_meta, "scratch": p_scratch})
        elif len(rows):  # how well each model predicts her held-out trees (the DP with the data-collection leader)
            cross_entropy[k + 1] = {s: predictive_loss(tables, models[s], rows, solver, parallel=parallel,
                                                       sigma=model.sigma(learned[s]) if learned.get(s) is not None
                                                       else None)
                                    for s in ("adapted", "meta", "scratch", "oracle") if s in models}
        p_served = p_adapted  # what plans for her as "adapted"
        if "adapted" in models and config.adapt.plan_choice == "guarded" and road is None and \
                (sim is None or sim.without_cars):  # one plan serves every step: the guard (issue 29)
            on = (config, tables, model) if sim is None else (sim.config, sim.tables, sim.planning_model(model))
            plan_choices[k + 1], p_served = _guard(*on, k, p_meta, p_adapted, solver, parallel)
            if plan_choices[k + 1]["kappa"] < 1:  # a plan nearer the meta model serves her better, as the adapted one sees it
                models["adapted"], learned["adapted"] = model.utility(p_served), p_served
        served = {"adapted": p_served, "meta": p_meta, "scratch": p_scratch}  # each scheme's parameters
        needed = sorted((set(schemes) - {"online", "idm"}) | ({"adapted"} if k in forced_cases else set()))  # one order
        # the oracle knows her sigma; a model that learns her engagement plans with its s_t (SPEC 17)
        knows = lambda s: sc.driver_sigma(k) if s == "oracle" else (  # noqa: E731
            model.sigma(learned[s]) if learned.get(s) is not None else None)
        if args.sim == "highway":
            plans = {}
        elif road is not None:  # traffic: a new plan at every step of every drive (SPEC 14)
            w_of = _traffic_coefficients(model, k, tables, p_meta, p_adapted if "adapted" in models else None, p_scratch)
            plans = {s: traffic_planner(road, models[s], w_of.get(s), k, solver, parallel, config.plan.terminal_value,
                                        config.plan.terminal_stages, sigma=knows(s)) for s in needed}
        else:
            plans = {s: make_plan(tables, models[s], k, solver, parallel=parallel, terminal=config.plan.terminal_value,
                                  terminal_stages=config.plan.terminal_stages, sigma=knows(s)) for s in needed}
        n_eps = args.episodes if args.driver == "sample" else 1
        if args.drives:  # one driver, D drives in a row from seeded starts, the same under every scheme
            order = torch.randint(len(starts_of[k]), (args.drives,), generator=torch.Generator().manual_seed(seed + k))
            drive_starts = [starts_of[k][int(i)] for i in order]
            for scheme in schemes:
                episodes += _drives(args, config, tables, model, p_meta, k, scheme, plans.get(scheme), drive_starts,
                                    gen, parallel, road, sim, served.get(scheme), seed)
        for scheme in schemes if args.sim == "highway" and not args.drives else ():  # the drives in highway-env (SPEC 15)
            gw = None if scheme == "idm" else sim.model_of(scheme, k, model, served.get(scheme))
            for start in starts_of[k]:
                for e in range(n_eps):
                    ep = _highway_drive(args, config, sim, k, scheme, gw, start, seed + e, gen)
                    rec = _record(sc, k, scheme, start, ep, action_name, state_of, e)
                    rec.update(mismatch=ep.mismatch, seconds=round(ep.seconds, 3))
                    episodes.append(rec)
                    if start == own_start.get(k) and e == 0:
                        paper_eps[(k, scheme)] = ep
        for scheme in schemes if not args.drives and args.sim == "grid" else ():
            for start in starts_of[k]:
                for e in range(n_eps):
                    if road is not None:
                        ep = run_traffic_episode(road, plans[scheme], k, start, config.step_limit,
                                                 config.plan.planner_action, args.driver, gen)
                    else:
                        ep = run_episode(tables, plans[scheme], k, start, config.step_limit,
                                         config.plan.planner_action, args.driver, gen)
                    episodes.append(_record(sc, k, scheme, start, ep, action_name, state_of, e))
                    if start == own_start.get(k) and e == 0:
                        paper_eps[(k, scheme)] = ep
        if args.sweep:
            for scheme in schemes:
                for start in starts_of[k]:
                    sweeps.append(_sweep(tables, plans[scheme], k, scheme, start, config.step_limit, sc, state_of,
                                         road))
        if k in forced_cases:
            start = own_start[k]
            force = [{"state": state_index(sc, s), "action": a} for s, a in forced_cases[k]]
            base = run_episode(tables, plans["adapted"], k, start, config.step_limit)
            ep = run_episode(tables, plans["adapted"], k, start, config.step_limit, force=force)
            forced_runs.append({"baseline": _record(sc, k, "adapted", start, base, action_name, state_of),
                                "forced": _record(sc, k, "adapted", start, ep, action_name, state_of),
                                "forced_actions": [{"state": list(s), "action": action_name(a)}
                                                   for s, a in forced_cases[k]]})
            paper_eps[(k, "forced-base")], paper_eps[(k, "forced")] = base, ep

    if args.drives:
        _drive_regrets(episodes, tables, args.logdir if parallel.is_writer else None)
    summary = _summary(episodes)
    if sim is not None:
        summary = _with_mismatch(summary, episodes)
    result = {"torchstack_version": ck.get("package_version"), "checkpoint": os.path.abspath(args.ckpt), "sim": args.sim,
              "model": model.kind, "coefficients": coefficients, "held_out_cross_entropy": cross_entropy,
              "plan_choice": plan_choices,
              "offsets_from": os.path.abspath(args.offsets_from) if args.offsets_from else None, "config": config.to_dict(), "seed": seed, "driver": args.driver, "starts": args.starts, "drives": args.drives,
              "summary": summary, "episodes": episodes, "forced": forced_runs, "sweep": _sweep_summary(sweeps)}
    if not parallel.is_writer:
        return 0
    _write_json(os.path.join(out, "results.json"), result)
    md = _markdown(result)
    with open(os.path.join(out, ".tmp-results.md"), "w") as f:
        f.write(md)
    os.replace(os.path.join(out, ".tmp-results.md"), os.path.join(out, "results.md"))
    if not args.no_figures:
        _figures(out, sc, paper_eps, types)
        if args.drives:
            _drive_figures(out, episodes)
    print(md.split("\n## Episodes")[0])
    print(f"results: {os.path.join(out, 'results.json')}, {os.path.join(out, 'results.md')}")
    return 0


def _drives(args, config, tables, model, p_meta, k, scheme, plan, starts, gen, parallel, road=None, sim=None,
            params=None, seed: int = 0):
    """The records of one driver's drives from ``starts`` in a row under one scheme: a fixed plan (among
    traffic, ``road``: a planner of a new plan every step), or ``online`` (SPEC 12: learning from her rows as
    she drives, :class:`torchstack.drive.online.assistant.OnlineAssistant`); with ``sim`` (a
    :class:`~torchstack.worlds.highway.HighwayAssistant`) the drives are highway-env's, the scheme's model
    ``params``, drive d seeded ``seed + d``."""
    from torchstack.drive.online.assistant import OnlineAssistant
    from torchstack.drive.planning.drives import run_episode, run_traffic_episode
    from torchstack.game.scenario import action_name, state_of
    from torchstack.game.solver import LeaderSolverOptions
    sc = config.scenario
    assistant = None
    solver = LeaderSolverOptions.from_config(config.solver)
    if scheme == "online" and sim is not None:  # learning from her answers in highway-env (on its planning tables)
        assistant = OnlineAssistant(sim.tables, sim.online_model(model), p_meta, config.online, config.adapt,
                                    config.plan, solver, parallel=parallel, road=sim.online_road())
    elif scheme == "online":
        assistant = OnlineAssistant(tables, model, p_meta, config.online, config.adapt, config.plan, solver,
                                    parallel=parallel, road=road)
    gw = sim.model_of(scheme, k, model, params) if sim is not None and assistant is None and scheme != "idm" else None
    out = []
    for d, start in enumerate(starts):
        if sim is not None:
            if assistant is not None:
                ep = sim.drive_online(assistant, k, state_of(sc, start), seed + d, config.step_limit, args.driver, gen)
            else:
                ep = _highway_drive(args, config, sim, k, scheme, gw, start, seed + d, gen)
            rec = _record(sc, k, scheme, start, ep, action_name, state_of)
            rec.update(mismatch=ep.mismatch, seconds=round(ep.seconds, 3))
            if assistant is not None:
                c = assistant.coefficients()
                rec.update(explored=ep.explored, coefficients=None if c is None else c.tolist(),
                           observed_steps=len(assistant.rows))
        elif assistant is None and road is not None:
            ep = run_traffic_episode(road, plan, k, start, config.step_limit, config.plan.planner_action, args.driver,
                                     gen)
            rec = _record(sc, k, scheme, start, ep, action_name, state_of)
        elif assistant is None:
            ep = run_episode(tables, plan, k, start, config.step_limit, config.plan.planner_action, args.driver, gen)
            rec = _record(sc, k, scheme, start, ep, action_name, state_of)
        else:
            ep = assistant.drive(k, start, gen, args.driver)
            rec = _record(sc, k, scheme, start, ep, action_name, state_of)
            c = assistant.coefficients()
            rec.update(explored=ep.explored, coefficients=None if c is None else c.tolist(), lam_hat=assistant.lam_hat,
                       observed_steps=len(assistant.rows),
                       unsafe_explored=sum(e and u for e, u in zip(ep.explored, ep.unsafe)))
        rec["drive"] = d + 1
        s_hat = None if assistant is None else assistant.model.engagement(assistant.params)
        if s_hat is not None:  # her engagement after the drive, s_0 adapted on her rows (SPEC 17)
            rec["engagement"] = s_hat.tolist()
        out.append(rec)
    return out


def _highway_drive(args, config, sim, k, scheme, gw, start, seed, gen):
    """One drive of driver ``k`` in highway-env from flat ``start``: under the planner ``gw``
    (:meth:`~torchstack.worlds.highway.HighwayAssistant.model_of`), or highway-env's own IDM/MOBIL car
    (``idm``: no assistant, the baseline)."""
    from torchstack.game.scenario import state_of
    sc = config.scenario
    if scheme == "idm":
        return sim.drive_idm(k, state_of(sc, start), seed, config.step_limit)
    return sim.drive(gw, k, state_of(sc, start), seed, config.step_limit, config.plan.planner_action, args.driver, gen)


def _drive_regrets(episodes, tables, logdir):
    """Each drive's regret against the oracle's drive from the same start (same type, same drive), and
    for the online scheme its coefficient error (effective coefficients, where she has any); logged to
    TensorBoard under ``logdir`` (if given)."""
    from torchstack.learn.features import effective_coefficients, true_coefficients
    oracle = {(e["type"], e["drive"]): e["reward"] for e in episodes if e["scheme"] == "oracle"}
    true = effective_coefficients(true_coefficients(tables).cpu())
    for e in episodes:
        e["regret"] = round(oracle[(e["type"], e["drive"])] - e["reward"], 6)
        if e.get("coefficients") is not None and not bool(true[e["type"] - 1].isnan().any()):
            err = effective_coefficients(torch.tensor(e["coefficients"])) - true[e["type"] - 1]
            e["coefficient_error"] = round(float(err.norm()), 6)
    if logdir:
        from torch.utils.tensorboard import SummaryWriter
        with SummaryWriter(logdir) as writer:
            for e in episodes:
                writer.add_scalar(f"type{e['type']}/{e['scheme']}/regret", e["regret"], e["drive"])
                if e.get("coefficients") is not None:
                    from torchstack.game.scenario import COEFFICIENTS
                    for name, v in zip(COEFFICIENTS, e["coefficients"]):
                        writer.add_scalar(f"type{e['type']}/online/coefficients/{name}", v, e["drive"])
                    if "coefficient_error" in e:
                        writer.add_scalar(f"type{e['type']}/online/coefficient_error", e["coefficient_error"], e["drive"])


def _guard(config, tables, model, k, p_meta, p_adapted, solver, parallel) -> tuple:
    """``adapt.plan_choice = "guarded"`` (issue 29): ``({"kappa", "expected"}, params)``, the plan that serves driver
    ``k`` as "adapted" (kappa of the way from the meta model to the adapted one), what the adapted model expects of
    each candidate, and the parameters of the chosen plan (:mod:`torchstack.drive.planning.choice`)."""
    from torchstack.drive.planning.choice import guarded_plan
    kappa, params, values = guarded_plan(tables, model, p_meta, p_adapted, k, config, solver, parallel)
    return {"kappa": kappa, "expected": [round(float(v), 6) for v in values]}, params


def _road_cross_entropy(model, tables, k, rows, solver, parallel, params: dict) -> dict:
    """Held-out cross-entropy per scheme of a structured model whose trees were drawn on roads (SPEC 14);
    the oracle is her true coefficients (none for a driver given by her table)."""
    from torchstack.learn.layouts import roads_predictive_loss
    if model.kind == "tabular":
        return {}
    if tables.config.driver_types[k].has_coefficients:
        from torchstack.game.layouts import driver_coefficients
        params = {**params, "oracle": driver_coefficients(tables, k)}
    return {s: roads_predictive_loss(model.roads, model.features.c3, p, rows, solver, parallel)
            for s, p in params.items() if p is not None}


def _traffic_coefficients(model, k, tables, p_meta, p_adapted, p_scratch) -> dict:
    """Per scheme, the coefficients the planner sees the vehicles with (drive/traffic.py): the model's
    own (a structured model's w), her true ones for the oracle, the leader's for the tabular model."""
    from torchstack.game.layouts import driver_coefficients, leader_coefficients
    out = {"oracle": driver_coefficients(tables, k), "identifiable": driver_coefficients(tables, k)}
    for scheme, params in (("meta", p_meta), ("adapted", p_adapted), ("scratch", p_scratch)):
        out[scheme] = model.coefficients(params) if model.kind != "tabular" and params is not None \
            else leader_coefficients(tables)
    return out


def _record(sc, k, scheme, start, ep, action_name, state_of, episode=0):
    return {"type": k + 1, "start": list(state_of(sc, start)), "scheme": scheme, "episode": episode,
            "reached": ep.reached, "crashed": ep.crashed, "steps": ep.steps, "reward": round(ep.total_reward, 6),
            "states": [list(state_of(sc, s)) for s in ep.states],
            "leader_actions": [action_name(a) for a in ep.leader_actions],
            "driver_actions": [action_name(b) for b in ep.driver_actions],
            "forced_applied": ep.forced_applied, "notes": ep.notes}


def _sweep(tables, plan, k, scheme, start, max_steps, sc, state_of, road=None):
    """Every single deviation of one baseline drive: at each step, each other driver action, once (among
    traffic, ``road``: a new plan every step; a case records whether the drive crashed)."""
    from torchstack.drive.planning.drives import run_episode, run_traffic_episode

    def drive(force=None):
        if road is not None:
            return run_traffic_episode(road, plan, k, start, max_steps, force=force)
        return run_episode(tables, plan, k, start, max_steps, force=force)
    base = drive()
    cases = []
    for step, own in enumerate(base.driver_actions):
        for b in range(tables.next_state.shape[2]):
            if b == own:
                continue
            ep = drive([{"step": step, "action": b}])
            cases.append({"step": step, "action": b, "reached": ep.reached, "crashed": ep.crashed,
                          "delay": ep.steps - base.steps if ep.reached and base.reached else None})
    return {"type": k + 1, "scheme": scheme, "start": list(state_of(sc, start)), "baseline_reached": base.reached,
            "baseline_steps": base.steps, "cases": cases}


def _sweep_summary(sweeps):
    out = []
    for sw in sweeps:
        n = len(sw["cases"])
        rec = sum(c["reached"] for c in sw["cases"])
        delays = [c["delay"] for c in sw["cases"] if c["delay"] is not None]
        out.append({**{k: v for k, v in sw.items() if k != "cases"}, "deviations": n, "recovered": rec,
                    "recovered_fraction": rec / n if n else None,
                    "mean_delay": sum(delays) / len(delays) if delays else None, "cases": sw["cases"]})
    return out


def _with_mismatch(summary, episodes):
    """The summary's rows with the abstraction's mismatch in highway-env (SPEC 15): the share of steps whose
    next state or crash differs from the game's prediction, by cause, and the mean seconds of a drive."""
    for s in summary:
        eps = [e for e in episodes if e["type"] == s["type"] and e["scheme"] == s["scheme"]]
        steps = [m for e in eps for m in e["mismatch"]]
        causes = {}
        for m in steps:
            for c in m:
                causes[c] = causes.get(c, 0) + 1
        s["steps_total"], s["mismatched_steps"] = len(steps), sum(bool(m) for m in steps)
        s["mismatch_by_cause"] = causes
        s["mean_seconds"] = sum(e["seconds"] for e in eps) / max(len(eps), 1)
    return summary


def _summary(episodes):
    """Per (type, scheme): episodes, successes, mean steps and reward, and where the oracle ran from
    the same starts, the mean regret (the oracle's accumulated reward minus this scheme's)."""
    oracle = {(e["type"], tuple(e["start"]), e["episode"], e.get("drive")): e["reward"] for e in episodes
              if e["scheme"] == "oracle"}
    out = {}
    for e in episodes:
        key = f"type {e['type']} / {e['scheme']}"
        s = out.setdefault(key, {"type": e["type"], "scheme": e["scheme"], "episodes": 0, "reached": 0,
                                 "crashed": 0, "steps": 0.0, "reward": 0.0})
        s["episodes"] += 1
        s["reached"] += int(e["reached"])
        s["crashed"] += int(e.get("crashed", False))
        s["steps"] += e["steps"]
        s["reward"] += e["reward"]
        ref = oracle.get((e["type"], tuple(e["start"]), e["episode"], e.get("drive")))
        if ref is not None:
            s.setdefault("regret", 0.0)
            s["regret"] += ref - e["reward"]
    for s in out.values():
        s["success_rate"] = s["reached"] / s["episodes"]
        s["mean_steps"] = s.pop("steps") / s["episodes"]
        s["mean_reward"] = s.pop("reward") / s["episodes"]
        s["mean_regret"] = s.pop("regret") / s["episodes"] if "regret" in s else None
    return list(out.values())


def _markdown(r):
    sc = r["config"]
    offsets = f", row means from {r['offsets_from']}" if r.get("offsets_from") else ""
    lines = [f"# Evaluation ({r['model']} model{offsets}, {sc['goal_reward']} goal reward, driver {r['driver']}, "
             f"starts {r['starts']})", "",
             "| type | scheme | episodes | reached | crashed | success rate | mean steps | mean reward | mean regret |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for s in r["summary"]:
        regret = "-" if s["mean_regret"] is None else f"{s['mean_regret']:.3f}"
        lines.append(f"| {s['type']} | {s['scheme']} | {s['episodes']} | {s['reached']} | {s['crashed']} | "
                     f"{s['success_rate']:.2f} | {s['mean_steps']:.2f} | {s['mean_reward']:.3f} | {regret} |")
    if r.get("sim") == "highway":
        lines += ["", "## The abstraction in highway-env (steps whose next state or crash the game did not predict)", "",
                  "| type | scheme | steps | mismatched | by cause | mean seconds per drive |", "| --- | --- | --- | --- | --- | --- |"]
        for s in r["summary"]:
            causes = ", ".join(f"{c} {n}" for c, n in sorted(s["mismatch_by_cause"].items())) or "-"
            lines.append(f"| {s['type']} | {s['scheme']} | {s['steps_total']} | {s['mismatched_steps']} | {causes} | "
                         f"{s['mean_seconds']:.2f} |")
    if r["coefficients"]:
        names = ("c11", "c12", "c21", "c22", "c23", "c4")
        lines += ["", "## Coefficients (adapted / meta / true)", "", "| type | " + " | ".join(names) + " |",
                  "| --- |" + " --- |" * len(names)]
        for t, c in r["coefficients"].items():
            true = sc["driver_types"][int(t) - 1]
            tv = [*true["c1"], *true["c2"], true["c4"]] if "c1" in true else ["none"] * len(names)  # utility drivers
            lines.append(f"| {t} | " + " | ".join(f"{a:.2f} / {m:.2f} / {v if isinstance(v, str) else f'{v:g}'}"
                                                  for a, m, v in zip(c["adapted"], c["meta"], tv)) + " |")
    if r.get("plan_choice"):
        lines += ["", "## The plan that serves each driver as adapted (adapt.plan_choice = guarded: kappa of the way from "
                  "the meta model to the adapted one; what the adapted model expects of each candidate's plan, mean over "
                  "every start, from kappa = 0 to 1)", "", "| type | kappa | expected |", "| --- | --- | --- |"]
        for t, c in r["plan_choice"].items():
            lines.append(f"| {t} | {c['kappa']:g} | {' / '.join(f'{v:.3f}' for v in c['expected'])} |")
    if r.get("held_out_cross_entropy"):
        ce = r["held_out_cross_entropy"]
        names = [s for s in ("adapted", "meta", "scratch", "oracle") if any(s in v for v in ce.values())]
        lines += ["", "## Held-out cross-entropy per observed decision (oracle: her true utility)", "",
                  "| type | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(names)]
        for t, v in ce.items():
            lines.append(f"| {t} | " + " | ".join(f"{v[s]:.3f}" if s in v else "-" for s in names) + " |")
    if r.get("drives"):
        lines += _drives_markdown(r["episodes"], r["drives"])
    if r["forced"]:
        lines += ["", "## Forced deviations (paper Figs. 4-5)", "",
                  "| type | forced | baseline reached / steps | forced reached / steps | applied | notes |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for f in r["forced"]:
            b, e = f["baseline"], f["forced"]
            fa = "; ".join(f"{x['action']} at {x['state']}" for x in f["forced_actions"])
            lines.append(f"| {b['type']} | {fa} | {b['reached']} / {b['steps']} | {e['reached']} / {e['steps']} | "
                         f"{e['forced_applied']} | {'; '.join(e['notes']) or '-'} |")
    if r["sweep"]:
        lines += ["", "## Robustness sweep (every single deviation of each baseline drive)", "",
                  "| type | scheme | start | baseline reached / steps | deviations | recovered | fraction | mean delay |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for w in r["sweep"]:
            frac = "-" if w["recovered_fraction"] is None else f"{w['recovered_fraction']:.2f}"
            delay = "-" if w["mean_delay"] is None else f"{w['mean_delay']:.2f}"
            lines.append(f"| {w['type']} | {w['scheme']} | {w['start']} | {w['baseline_reached']} / {w['baseline_steps']} "
                         f"| {w['deviations']} | {w['recovered']} | {frac} | {delay} |")
        lines.append("")
        lines.append("A deviation counts as recovered when the drive still reaches the goal; where the baseline "
                     "itself does not reach it, recovery means reaching it anyway.")
    lines += ["", "## Episodes", ""]
    for e in r["episodes"][:200]:
        lines.append(f"- type {e['type']} {e['scheme']} from {e['start']}: "
                     f"{'reached' if e['reached'] else 'not reached'} in {e['steps']} steps, reward {e['reward']:.3f}: "
                     + " ".join(str(s) for s in e["states"]))
    return "\n".join(lines) + "\n"


def _by_scheme_and_drive(episodes, key):
    """scheme -> ``[types, drives]`` of ``key`` per record (drive mode), for tables and figures."""
    out = {}
    for e in episodes:
        if key in e:
            out.setdefault(e["scheme"], {}).setdefault(e["type"], {})[e["drive"]] = e[key]
    return {s: [[v[d] for d in sorted(v)] for _, v in sorted(per.items())] for s, per in out.items()}


def _drives_markdown(episodes, drives):
    regret = _by_scheme_and_drive(episodes, "regret")
    lines = ["", f"## {drives} drives in a row per type (regret against the oracle from the same start, mean over "
             "types)", "", "| scheme | drive 1 | drive 5 | drive 10 | last drive | cumulative | success | explored steps "
             "| unsafe explored |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for scheme, per_type in regret.items():
        at = lambda d: sum(t[d - 1] for t in per_type if len(t) >= d) / len(per_type)  # noqa: E731
        mine = [e for e in episodes if e["scheme"] == scheme]
        cum = sum(sum(t) for t in per_type) / len(per_type)
        explored = sum(sum(e.get("explored", [])) for e in mine)
        unsafe = sum(e.get("unsafe_explored", 0) for e in mine)
        lines.append(f"| {scheme} | {at(1):.3f} | {at(min(5, drives)):.3f} | {at(min(10, drives)):.3f} | {at(drives):.3f} "
                     f"| {cum:.3f} | {sum(e['reached'] for e in mine) / len(mine):.2f} | "
                     f"{explored if scheme == 'online' else '-'} | {unsafe if scheme == 'online' else '-'} |")
    return lines


def _drive_figures(out, episodes):
    from torchstack.plots import save_curves_figure
    regret = _by_scheme_and_drive(episodes, "regret")
    save_curves_figure(os.path.join(out, "drives_regret.png"), regret, xlabel="drive", ylabel="regret per drive",
                       title="regret against the oracle, drive by drive (over types)")
    err = _by_scheme_and_drive(episodes, "coefficient_error")
    if err:
        save_curves_figure(os.path.join(out, "drives_coefficient_error.png"), err, xlabel="drive",
                           ylabel="coefficient error", title="online: |w - w_true| (effective) after each drive")


def _write_json(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def _figures(out, sc, eps, types):
    from torchstack.plots import save_drive_strip, save_reward_figure, save_trajectory_figure
    for k in types:  # paper Fig. 3, with the oracle (true utility) below the adapted drive for comparison
        panels = [(s, eps[(k, s)]) for s in ("adapted", "oracle") if (k, s) in eps]
        if panels and sc.traffic:  # the vehicles move: a strip of frames, one per step (SPEC 14)
            s, e = panels[0]
            save_drive_strip(os.path.join(out, f"drive_type{k + 1}_{s}.png"), sc, e.states,
                             f"type {k + 1}, {s}: {'crashed' if e.crashed else 'reached' if e.reached else 'not reached'}"
                             f", {e.steps} steps")
        if panels:
            save_trajectory_figure(os.path.join(out, f"fig3_type{k + 1}_adapted.png"), sc, [e.states for _, e in panels],
                                   [f"type {k + 1}, {s}: {'reached' if e.reached else 'not reached'}, {e.steps} steps"
                                    for s, e in panels])
    base = [(s, eps[(4, s)]) for s in ("driver-only", "meta") if (4, s) in eps]
    if base:
        save_trajectory_figure(os.path.join(out, "fig2b_type5_baselines.png"), sc, [e.states for _, e in base],
                               [f"type 5, {s}: {'reached' if e.reached else 'not reached'}, {e.steps} steps"
                                for s, e in base])
    for k, name in ((2, "fig4b_type3_forced.png"), (4, "fig5b_type5_forced.png")):
        if (k, "forced") in eps:
            save_reward_figure(os.path.join(out, name), {"baseline": eps[(k, "forced-base")].rewards,
                                                         "forced deviations": eps[(k, "forced")].rewards},
                               title=f"type {k + 1}: driver's accumulated reward")
            save_trajectory_figure(os.path.join(out, name.replace("b_", "a_")), sc,
                                   [eps[(k, "forced-base")].states, eps[(k, "forced")].states],
                                   [f"type {k + 1} baseline", f"type {k + 1} with forced deviations"])


if __name__ == "__main__":
    run_main("evaluate.py", main)
