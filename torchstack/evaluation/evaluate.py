"""The evaluation of a meta checkpoint in a world (SPEC 8-9, paper Sec. 5): every type, scheme and start.

Per driver type: the meta model adapted to her trees (Alg. 3), from scratch too, and the schemes' planners
(:func:`~torchstack.drive.planning.plans.planner_of`: adapted, meta, driver-only, oracle, scratch,
identifiable; under ``adapt.plan_choice = "guarded"`` the adapted scheme announces the plan of the model on
the way from the meta to the adapted one that the adapted model expects most of); how well each model predicts
her held-out trees; then her drives in the world under each scheme, from each start (``episodes`` sampled
drives of each with the ``sample`` driver), or ``drives`` drives in a row from seeded starts (the ``online``
scheme learns from her as she drives, SPEC 12), the robustness sweep and the paper's forced deviations (where
the world is the game itself). :func:`evaluation_spec` checks what is asked for; :func:`evaluate` returns an
:class:`Evaluation`: its records, summary, markdown and figures.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field

import torch

from ..cli import UsageError, parse_state
from ..config import Config
from ..drive.online import OnlineAssistant, OnlineEpisode
from ..drive.planning import (
    SCHEMES,
    STOCHASTIC,
    Autopilot,
    PlanAssistant,
    Plans,
    drive,
    forced_deviations,
    guarded_plan,
    planner_of,
    start_of,
)
from ..game.distributed import LOCAL
from ..game.goal import goal_mask
from ..game.lanes import on_road
from ..game.scenario import action_name, all_states, build_tables, state_index, state_of
from ..game.solver import LeaderSolverOptions
from ..game.traffic import collisions
from ..learn.adaptation import adapt_parameters
from ..learn.layouts import roads_predictive_loss
from ..learn.meta import predictive_loss, replace_row_means
from ..learn.models import driver_model, model_of, params_to
from ..training import held_out, training_pool
from . import report
from .records import DriveRecord, drive_regrets, summary, sweep_summary, with_mismatch


@dataclass(frozen=True)
class EvaluationSpec:
    """What to evaluate (:func:`evaluation_spec` makes and checks one)."""

    types: tuple
    """0-based driver types."""
    schemes: tuple
    starts: dict
    """0-based type -> the flat states her drives start from."""
    starts_label: str
    """``paper``, ``all`` or the list given (results.json's ``starts``)."""
    seed: int
    driver: str = "argmax"
    episodes: int = 1
    drives: int | None = None
    sweep: bool = False
    own_start: dict = field(default_factory=dict)
    """0-based type -> her own start (the paper's figures)."""
    forced: dict = field(default_factory=dict)
    """0-based type -> the paper's forced deviations ``[(state [p, y, v], action)]``."""
    offsets: dict | None = None
    """A features checkpoint whose adapted row means replace the tabular utilities' (``--offsets-from``)."""
    logdir: str | None = None


def evaluation_spec(config: Config, world, types=None, schemes=None, starts=None, driver: str = "argmax",
                    episodes: int = 1, drives: int | None = None, sweep: bool = False, seed: int | None = None,
                    offsets: dict | None = None, logdir: str | None = None) -> EvaluationSpec:
    """An :class:`EvaluationSpec` for ``config``'s scenario in ``world``, checked (UsageError in one line, named
    as the command's options). ``types``: 0-based (default all); ``schemes``: default the world's; ``starts``:
    ``paper`` (each type's own start), ``all`` or ``"p,y,v;p,y,v"`` (default ``all`` with ``drives``, else
    ``paper``); ``drives``: D drives in a row per type (default 20 with the online scheme)."""
    sc = config.scenario
    types = tuple(range(sc.num_types)) if types is None else tuple(types)
    known = (*world.schemes, "online", *world.own_schemes)
    schemes = [*world.schemes, *world.own_schemes] if schemes is None else list(schemes)
    for s in schemes:
        if s not in (*SCHEMES, "online", *world.own_schemes):
            raise UsageError(f"--schemes: unknown scheme {s!r} (choose from {', '.join(known)})")
        if s not in known:
            raise UsageError(f"--sim {world.name}: the {s} scheme is not driven there (it takes {', '.join(known)})")
    if not world.exact and (sweep or offsets is not None):
        raise UsageError(f"--sim {world.name}: {'--sweep' if sweep else '--offsets-from'} runs where the world is the "
                         "game itself (--sim grid)")
    if drives is None and "online" in schemes:
        drives = 20
    if drives is not None:
        if drives < 1:
            raise UsageError(f"--drives {drives}: expected a positive number")
        if sweep:
            raise UsageError("--sweep drives each start once; it does not go with --drives")
        if "oracle" not in schemes:  # the regret of each drive is against the oracle from the same start
            schemes.append("oracle")
    elif logdir:
        raise UsageError("--logdir needs --drives (or --schemes online)")
    if episodes < 1:
        raise UsageError(f"--episodes {episodes}: expected a positive number")
    if world.own_starts:  # the world places her car at each reset: one start, --episodes seeds of it
        if starts is not None:
            raise UsageError(f"--starts: {world.name}'s task places her car itself (drive --episodes N seeds of it)")
        starts_of = {k: [state_index(sc, start_of(sc, k) or state_of(sc, 0))] for k in types}
        return EvaluationSpec(types, tuple(schemes), starts_of, "task", sc.seed if seed is None else seed, driver,
                              episodes, drives, sweep, {}, {}, offsets, logdir)
    starts = starts or ("all" if drives else "paper")
    missing = [k + 1 for k in types if start_of(sc, k) is None]
    if starts == "paper" and missing:
        raise UsageError(f"--starts paper: type {missing[0]} has no start state in this scenario "
                         f"(set driver_types[{missing[0] - 1}].start in the config, or use --starts all or a list)")
    own = {k: state_index(sc, start_of(sc, k)) for k in types if start_of(sc, k) is not None}
    forced = {k: v for k, v in forced_deviations(sc).items() if k in types and world.exact and not sc.traffic}
    if starts == "paper":
        starts_of = {k: [own[k]] for k in types}
    elif starts == "all":
        cars = {tuple(c[:2]) for c in sc.traffic}  # no drive starts inside a vehicle, or where every move meets one
        doomed = set(collisions(sc, 0).flatten(1).all(1).nonzero().flatten().tolist()) if sc.traffic else set()
        states, obstacles = all_states(sc), set(map(tuple, sc.obstacles))
        away = (goal_mask(sc, states) | ~on_road(sc, states[:, 0], states[:, 1])).tolist()  # in the goal, off the road
        every = [s for s in range(sc.num_states) if tuple(state_of(sc, s)[:2]) not in obstacles | cars
                 and not away[s] and s not in doomed]
        starts_of = {k: every for k in types}
    else:
        listed = [parse_state(x, sc) for x in starts.split(";") if x.strip()]
        starts_of = {k: listed for k in types}
    return EvaluationSpec(types, tuple(schemes), starts_of, starts, sc.seed if seed is None else seed, driver, episodes,
                          drives, sweep, own, forced, offsets, logdir)


@dataclass
class Evaluation:
    """An evaluation's results: its records and summaries (results.json is :meth:`to_dict`), :meth:`markdown`,
    :meth:`figures`."""

    header: dict
    """Provenance: version, checkpoint, world, model, config, seed, driver, starts, drives."""
    coefficients: dict
    held_out_cross_entropy: dict
    plan_choice: dict
    records: list
    """:class:`~torchstack.evaluation.records.DriveRecord` per drive."""
    summary: list
    forced: list
    sweep: list
    paper_episodes: dict = field(default_factory=dict, repr=False)
    """(0-based type, scheme) -> the episode from her own start, for the figures."""

    def to_dict(self) -> dict:
        h = self.header
        by_type = lambda d: {str(k): v for k, v in d.items()}  # noqa: E731  (results.json's keys: "1".."N")
        return {"torchstack_version": h["torchstack_version"], "checkpoint": h["checkpoint"], "sim": h["sim"],
                "model": h["model"], "coefficients": by_type(self.coefficients),
                "held_out_cross_entropy": by_type(self.held_out_cross_entropy),
                "plan_choice": by_type(self.plan_choice),
                "offsets_from": h["offsets_from"], "config": h["config"], "seed": h["seed"], "driver": h["driver"],
                "starts": h["starts"], "drives": h["drives"], "summary": self.summary,
                "episodes": [r.to_dict() for r in self.records], "forced": self.forced, "sweep": self.sweep}

    def markdown(self) -> str:
        return report.markdown(self.to_dict())

    def write(self, out: str, figures: bool = False) -> None:
        """results.json and results.md (atomically) and, with ``figures``, the figures, in the folder ``out``."""
        import json
        for name, text in (("results.json", json.dumps(self.to_dict(), indent=1)), ("results.md", self.markdown())):
            tmp = os.path.join(out, f".tmp-{name}")
            with open(tmp, "w") as f:
                f.write(text)
            os.replace(tmp, os.path.join(out, name))
        if figures:
            self.figures(out)

    def figures(self, out: str) -> None:
        """The paper's figures (and with drives in a row, their regret and coefficient error) in ``out``."""
        cfg = self.header["scenario"]
        report.figures(out, cfg, self.paper_episodes, self.header["types"])
        if self.header["drives"]:
            report.drive_figures(out, [r.to_dict() for r in self.records])


def evaluate(ck: dict, config: Config, world, spec: EvaluationSpec, records, parallel=LOCAL, device="cpu",
             checkpoint: str | None = None, offsets_from: str | None = None, progress: bool = False) -> Evaluation:
    """Adaptation, plans and drives of every (type, scheme, start) of ``spec`` in ``world`` (module docstring),
    with the meta checkpoint ``ck`` under ``config`` and her trees ``records`` (every type's)."""
    from tqdm import tqdm
    sc = config.scenario
    tables = build_tables(sc).to(device)
    pool, kept = training_pool(config, records), held_out(config, records).to(device)
    model = model_of(config, tables)  # her trees may be drawn among traffic (SPEC 14)
    here = model.on(world.tables)  # the same parameters plan in the world
    p_meta = params_to(ck["params"], device)
    offsets = None
    if spec.offsets is not None:
        f_model = driver_model("features", tables, spec.offsets["config"].train)
        offsets = (f_model, f_model.on(world.tables), params_to(spec.offsets["params"], device))
    solver = LeaderSolverOptions.from_config(config.solver)
    pc = config.plan
    out = Evaluation({}, {}, {}, {}, [], [], [], [])
    eps = spec.episodes if spec.driver in STOCHASTIC or world.own_starts else 1
    total = sum(len(spec.schemes) * (spec.drives or len(spec.starts[k]) * eps) for k in spec.types)
    bar = tqdm(total=total, desc=f"evaluating in {world.name}", disable=not (progress and parallel.is_writer),
               leave=False)
    p_adapted = None
    for k in spec.types:
        gen = torch.Generator().manual_seed(spec.seed)  # her own draws: the same whichever types are evaluated beside
        mine = pool.of_type(k).to(device)
        learned, utility = {"meta": p_meta}, {}
        if {"adapted", "identifiable"} & set(spec.schemes) or k in spec.forced:
            p_adapted = adapt_parameters(model, p_meta, mine, config.adapt, gen, solver, parallel=parallel)
            learned["adapted"] = p_adapted
            if model.learns_coefficients:
                out.coefficients[k + 1] = {"adapted": model.coefficients(p_adapted).tolist(),
                                           "meta": model.coefficients(p_meta).tolist()}
                if model.engagement(p_meta) is not None:  # her engagement s_t beside her sigma (SPEC 17)
                    out.coefficients[k + 1]["engagement"] = {"adapted": model.engagement(p_adapted).tolist(),
                                                             "meta": model.engagement(p_meta).tolist(),
                                                             "sigma": list(sc.driver_sigma(k))}
        if "scratch" in spec.schemes:
            learned["scratch"] = adapt_parameters(model, model.uninformed(config.train, sc.seed), mine, config.adapt,
                                                  gen, solver, parallel=parallel)
        own = {s: model.utility(p) for s, p in learned.items()}  # on the scenario's tables; in the world: utility
        utility = {s: here.utility(p) for s, p in learned.items()}
        if "identifiable" in spec.schemes:
            utility["identifiable"] = replace_row_means(world.tables.driver_reward[k], utility["adapted"])
        if offsets is not None:  # the tabular utilities with the structured model's row means (adapted to k)
            f_model, f_here, w_meta = offsets
            w_k = adapt_parameters(f_model, w_meta, mine, config.adapt, gen, solver, parallel=parallel)
            for s in ("adapted", "meta", "scratch"):
                if s in utility:
                    own[s] = replace_row_means(own[s], f_model.utility(w_k))
                    utility[s] = replace_row_means(utility[s], f_here.utility(w_k))
        rows = kept.of_type(k)
        if len(rows):
            out.held_out_cross_entropy[k + 1] = _cross_entropy(model, tables, k, rows, learned, own, solver, parallel)
        served = dict(learned)
        if "adapted" in learned and config.adapt.plan_choice == "guarded" and world.static:  # one plan serves it all
            kappa, served["adapted"], values = guarded_plan(world.tables, here, p_meta, p_adapted, k, world.config,
                                                            solver, parallel)
            out.plan_choice[k + 1] = {"kappa": kappa, "expected": [round(float(v), 6) for v in values]}
            if kappa < 1:  # a plan nearer the meta model serves her better, as the adapted one sees it
                utility["adapted"] = here.utility(served["adapted"])
        needed = sorted((set(spec.schemes) - {"online", *world.own_schemes}) | ({"adapted"} if k in spec.forced
                                                                                  else set()))
        plans = {}
        for s in needed:
            p = planner_of(s, world.tables, k, here, served.get(s), utility.get(s))
            if s in utility:  # the model's utility as planned with (with the offsets' row means, where given)
                p = p._replace(utility=utility[s])
            plans[s] = Plans.of(p, k, world, config, parallel)
        if spec.drives:  # one driver, D drives in a row from seeded starts, the same under every scheme
            order = torch.randint(len(spec.starts[k]), (spec.drives,), generator=torch.Generator().manual_seed(
                spec.seed + k))
            drive_starts = [spec.starts[k][int(i)] for i in order]
            for scheme in spec.schemes:
                out.records += _drives(config, world, here, p_meta, k, scheme, plans.get(scheme), drive_starts, gen,
                                       solver, parallel, spec, bar)
        for scheme in spec.schemes if not spec.drives else ():
            for start in spec.starts[k]:
                for e in range(eps):
                    ep = drive(world, _assistant(scheme, plans, pc), k, start, spec.seed + e, config.step_limit,
                               spec.driver, gen)
                    out.records.append(DriveRecord.of(sc, k, scheme, ep.states[0], ep, e, world.exact))
                    bar.update()
                    if start == spec.own_start.get(k) and e == 0:
                        out.paper_episodes[(k, scheme)] = ep
        if spec.sweep:
            for scheme in spec.schemes:
                for start in spec.starts[k]:
                    out.sweep.append(_sweep(world, plans[scheme], k, scheme, start, config.step_limit))
        if k in spec.forced:
            start = spec.own_start[k]
            force = [{"state": state_index(sc, s), "action": a} for s, a in spec.forced[k]]
            base = drive(world, PlanAssistant(plans["adapted"]), k, start, 0, config.step_limit)
            ep = drive(world, PlanAssistant(plans["adapted"]), k, start, 0, config.step_limit, force=force)
            out.forced.append({"baseline": DriveRecord.of(sc, k, "adapted", start, base).to_dict(),
                               "forced": DriveRecord.of(sc, k, "adapted", start, ep).to_dict(),
                               "forced_actions": [{"state": list(s), "action": action_name(a)}
                                                  for s, a in spec.forced[k]]})
            out.paper_episodes[(k, "forced-base")], out.paper_episodes[(k, "forced")] = base, ep
    bar.close()
    if spec.drives:
        drive_regrets(out.records, tables, spec.logdir if parallel.is_writer else None)
    out.summary = summary(out.records)
    if not world.exact:
        out.summary = with_mismatch(out.summary, out.records)
    out.sweep = sweep_summary(out.sweep)
    out.header = {"torchstack_version": ck.get("package_version"),
                  "checkpoint": os.path.abspath(checkpoint) if checkpoint else None, "sim": world.name,
                  "model": ck["model"], "offsets_from": os.path.abspath(offsets_from) if offsets_from else None,
                  "config": config.to_dict(), "seed": spec.seed, "driver": spec.driver, "starts": spec.starts_label,
                  "drives": spec.drives, "scenario": sc, "types": spec.types}
    return out


def evaluate_checkpoint(ckpt: str, sim: str = "grid", config_file: str | None = None, overrides=(), types=None,
                        schemes=None, starts=None, driver: str = "argmax", episodes: int = 1, drives: int | None = None,
                        sweep: bool = False, seed: int | None = None, data_dir: str = "data", device="cpu",
                        offsets_from: str | None = None, logdir: str | None = None, out: str | None = None,
                        figures: bool = False, progress: bool = False, parallel=LOCAL) -> Evaluation:
    """``python evaluate.py`` as a function: the meta checkpoint ``ckpt`` evaluated in the world ``sim`` (the options
    as :func:`evaluation_spec`'s; ``config_file`` / ``overrides``: what the checkpoint's scenario must match and the
    run options, as the commands take them; ``types`` 0-based). With ``out``, results.json and results.md (and with
    ``figures`` the figures) are written there, on the writing process. Computes in float64, as the commands do."""
    from ..cli import load_meta_checkpoint, world_of, writable_dir
    torch.set_default_dtype(torch.float64)
    from ..training import load_or_generate_data
    ck, config = load_meta_checkpoint(ckpt, config_file, list(overrides))
    world = world_of(sim, config, device)
    try:
        offsets = None if offsets_from is None else \
            checked_offsets(offsets_from, ck, ckpt, load_meta_checkpoint(offsets_from, None, [])[0])
        spec = evaluation_spec(config, world, types, schemes, starts, driver, episodes, drives, sweep, seed, offsets,
                               logdir)
        if out is not None:
            writable_dir(out, "output folder")
        records, _, _ = load_or_generate_data(config, build_tables(config.scenario),
                                              writable_dir(data_dir, "data folder"), parallel)
        result = evaluate(ck, config, world, spec, records, parallel, device, ckpt, offsets_from, progress)
    finally:
        world.close()
    if out is not None and parallel.is_writer:
        result.write(out, figures)
    return result


def _assistant(scheme: str, plans: dict, plan_cfg):
    """A fixed scheme's assistant: its plans, or the world's own driver."""
    return Autopilot() if scheme not in plans else PlanAssistant(plans[scheme], plan_cfg.planner_action)


def _drives(config, world, here, p_meta, k, scheme, plans, starts, gen, solver, parallel, spec, bar) -> list:
    """The records of one driver's drives from ``starts`` in a row under one scheme: its plans, or ``online``
    (SPEC 12: learning from her rows as she drives, :class:`~torchstack.drive.online.OnlineAssistant`); drive d
    seeded ``seed + d`` in the world."""
    sc = config.scenario
    online = None
    if scheme == "online":
        online = OnlineAssistant(world.tables, here, p_meta, config.online, config.adapt, config.plan, solver,
                                 parallel=parallel, road=world.road)
    out = []
    for d, start in enumerate(starts):
        if online is not None:
            ep = drive(world, online, k, start, spec.seed + d, config.step_limit, spec.driver, gen,
                       episode=OnlineEpisode)
        else:
            assistant = Autopilot() if plans is None else PlanAssistant(plans, config.plan.planner_action)
            ep = drive(world, assistant, k, start, spec.seed + d, config.step_limit, spec.driver, gen)
        rec = DriveRecord.of(sc, k, scheme, start, ep, exact=world.exact)
        if online is not None:
            c = online.coefficients()
            rec.extra.update(explored=ep.explored, coefficients=None if c is None else c.tolist(),
                             lam_hat=online.lam_hat, observed_steps=len(online.rows),
                             unsafe_explored=sum(e and u for e, u in zip(ep.explored, ep.unsafe)))
        rec.extra["drive"] = d + 1
        s_hat = None if online is None else online.model.engagement(online.params)
        if s_hat is not None:  # her engagement after the drive, s_0 adapted on her rows (SPEC 17)
            rec.extra["engagement"] = s_hat.tolist()
        out.append(rec)
        bar.update()
    return out


def _cross_entropy(model, tables, k: int, rows, learned: dict, own: dict, solver, parallel) -> dict:
    """How well each model predicts her held-out trees (the DP with the data-collection leader): each learned
    model's parameters, their utility ``own`` on the scenario's tables; the oracle is her true utility (or
    coefficients, among traffic: none for a driver given by her table)."""
    if model.roads is not None:  # her trees drawn on roads: each row on its own road and step (SPEC 14)
        from ..game.layouts import driver_coefficients
        params = dict(learned)
        if tables.config.driver_types[k].has_coefficients:
            params["oracle"] = driver_coefficients(tables, k)
        return {s: roads_predictive_loss(model.roads, model.features.c3, params[s], rows, solver, parallel)
                for s in ("adapted", "meta", "scratch", "oracle") if s in params}
    utilities = {s: (own[s], model.sigma(p)) for s, p in learned.items()}
    utilities["oracle"] = (tables.driver_reward[k], None)
    return {s: predictive_loss(tables, utilities[s][0], rows, solver, parallel=parallel, sigma=utilities[s][1])
            for s in ("adapted", "meta", "scratch", "oracle") if s in utilities}


def _sweep(world, plans, k: int, scheme: str, start: int, max_steps: int) -> dict:
    """Every single deviation of one baseline drive: at each step, each other driver action, once (a case
    records whether the drive still reached the goal, whether it crashed, and how many steps later)."""
    base = drive(world, PlanAssistant(plans), k, start, 0, max_steps)
    cases = []
    for step, own in enumerate(base.driver_actions):
        for b in range(world.tables.next_state.shape[2]):
            if b == own:
                continue
            ep = drive(world, PlanAssistant(plans), k, start, 0, max_steps, force=[{"step": step, "action": b}])
            cases.append({"step": step, "action": b, "reached": ep.reached, "crashed": ep.crashed,
                          "delay": ep.steps - base.steps if ep.reached and base.reached else None})
    return {"type": k + 1, "scheme": scheme, "start": list(state_of(world.tables.config, start)),
            "baseline_reached": base.reached, "baseline_steps": base.steps, "cases": cases}


def checked_offsets(path: str, ck: dict, ckpt_path: str, offsets: dict) -> dict:
    """``--offsets-from``: the features checkpoint ``offsets`` (read from ``path``) for the tabular ``ck``."""
    if ck["model"] != "tabular":
        raise UsageError(f"--offsets-from: {ckpt_path} is a {ck['model']} checkpoint; the option is for tabular ones")
    if offsets["model"] != "features":
        raise UsageError(f"--offsets-from {path}: expected a features checkpoint, got {offsets['model']}")
    if dataclasses.replace(offsets["config"].scenario, seed=ck["config"].scenario.seed) != ck["config"].scenario:
        raise UsageError(f"--offsets-from {path}: made for another scenario than {ckpt_path}")
    return offsets
