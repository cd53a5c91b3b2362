#!/usr/bin/env python3
"""Speed and memory of torchstack on the current machine; the last line printed is JSON.

    python benchmarks/bench.py                 # the paper's scenario, full pipeline included
    python benchmarks/bench.py --quick         # no full pipeline (seconds instead of minutes)
    python benchmarks/bench.py --scale         # generated scenarios of 90..1200 states, 5..50 types
    python benchmarks/bench.py --profile       # where the time of one meta iteration goes
    python benchmarks/bench.py --device cuda   # the same on a GPU
    python benchmarks/bench.py --env           # the gymnasium environment's steps/s (one thread)
    python benchmarks/bench.py --contention    # train.py idle and beside a second copy of itself
    python benchmarks/bench.py --scale-configs paper,configs/traffic.toml,configs/highway_speed.toml
                                               # the default path (residual model, shielded plan) on real roads
"""
import argparse
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
PAPER = os.path.join(ROOT, "configs", "paper.toml")
"""The paper's setting (tabular, terminal): what the comparisons with the paper's code measure."""

import torch  # noqa: E402

SCALE_POINTS = ((90, 5), (300, 10), (600, 25), (1200, 50))


def peak_mb(device):
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


CLOCK = time.perf_counter
"""What :func:`timed` measures: wall time, or with ``--clock cpu`` this process's CPU time (on a
machine shared with other work, where wall time counts the waiting; one thread per process)."""


def timed(fn, device, repeat):
    fn()
    sync(device)
    t0 = CLOCK()
    for _ in range(repeat):
        fn()
    sync(device)
    return (CLOCK() - t0) / repeat


def generated_scenario(states: int, types: int, seed: int = 0):
    """A road with ``states`` states (3 lanes x 3 velocities x P positions when divisible, else
    4 velocities) and ``types`` driver types with coefficients drawn around the paper's."""
    from torchstack.config import DriverType, ScenarioConfig
    g = torch.Generator().manual_seed(seed)
    for lanes, vel in ((3, 3), (3, 4), (4, 3), (5, 3), (4, 5)):
        if states % (lanes * vel) == 0:
            break
    P = states // (lanes * vel)
    obstacles = sorted({(int(p), int(torch.randint(lanes, (1,), generator=g))) for p in range(3, P - 1, 4)})
    drivers = []
    for k in range(types):
        r = lambda lo, hi: float(lo + (hi - lo) * torch.rand(1, generator=g))  # noqa: E731
        drivers.append(DriverType(f"type {k + 1}", (r(0.3, 1.5), r(0, 0.1)), (r(0.5, 1.5), r(0.5, 2.5), 1.5), 10.0,
                                  float(torch.rand(1, generator=g) < 0.4)))
    return ScenarioConfig(positions=P, lanes=lanes, velocities=vel, obstacles=tuple(obstacles),
                          goal=(P - 1, 0, 0), driver_types=tuple(drivers), type_probs=tuple([1.0 / types] * types))


def meta_stepper(config, tables, records, device, first_order=False, parallel=None):
    """A function that runs one meta iteration (batch sampling included) from a fresh start,
    with the driver model of ``config.train.model`` (states sharded by ``parallel`` if given)."""
    from torchstack.game.distributed import LOCAL
    from torchstack.game.solver import LeaderSolverOptions
    from torchstack.game.warm import COLD, WarmStarts
    from torchstack.learn.data import TreeIndex
    from torchstack.learn.models import model_of, params_to
    from torchstack.training import fresh_state, sample_batch, training_pool
    state = fresh_state(config, tables)
    model = model_of(config, tables)
    alpha, beta, _ = model.steps(config.train)
    g = params_to(state.params, device)
    pool = TreeIndex.build(training_pool(config, records))
    options = LeaderSolverOptions(kernel=OPTIONS.get("kernel", "torch"))
    warm = WarmStarts(OPTIONS["warm_every"]) if OPTIONS.get("warm_every") else COLD  # the first call is cold

    def one():
        nonlocal g
        _, tr, te = sample_batch(config, pool, state.generator)
        g, _ = model.meta_iteration(g, tr, te, alpha, beta, first_order, options=options, parallel=parallel or LOCAL,
                                    warm=warm)

    return one


def meta_iteration_ms(config, tables, records, device, first_order, repeat):
    return 1000 * timed(meta_stepper(config, tables, records, device, first_order), device, repeat)


PROFILED = (  # (label, module file suffix, function name), for --profile
    ("meta iteration (all of it)", "meta.py", "meta_iteration"),
    ("  batch sampling (sample_batch)", "training.py", "sample_batch"),
    ("  leader subproblem, stage t = 3 (solve_leader)", "solver.py", "solve_leader"),
    ("    grid values, 3003 points x 90 states", "grid.py", "_grid_values"),
    ("    candidates: the 8 best grid points and other local maxima", "grid.py", "basin_candidates"),
    ("    refinement: trial points (gradient, Hessian, Newton solves, projection)", "solver.py", "_trial_points"),
    ("    refinement: objective at the trial points", "solver.py", "objective_columns"),
    ("  MAML step at t = 3 and t = 0 (maml_update, torch.func)", "meta.py", "maml_update"),
    ("  packing the stage batches (pack_stage)", "data.py", "pack_stage"),
)


def profile(config, tables, records, device, iterations):
    """cProfile of ``iterations`` second-order meta iterations: ms per iteration in each part."""
    import cProfile
    import pstats
    one = meta_stepper(config, tables, records, device)
    one()
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(iterations):
        one()
    prof.disable()
    sync(device)
    stats = pstats.Stats(prof).stats  # {(file, line, name): (cc, nc, tottime, cumtime, callers)}
    rows = {}
    for label, file, name in PROFILED:
        cum = sum(v[3] for k, v in stats.items() if k[0].endswith(file) and k[2] == name)
        rows[label] = 1000 * cum / iterations
    rows["  sample + meta iteration"] = rows["meta iteration (all of it)"] + rows["  batch sampling (sample_batch)"]
    return rows


SOLVERS = ("before", "now", "fast", "compiled", "warm", "compiled_warm")
"""``--solver``: ``before`` is benchmarks/solver_before.py (the leader solver before issue 20), ``now``
the package's with its defaults, ``fast`` the package's with the settings measured in issue 20 and
not made the default because results move (float32 grid values, stopping tolerance 1e-9;
docs/solver.md)."""
FAST = dict(tolerance=1e-9, grid_dtype=torch.float32)
COMPILED = dict(kernel="numba")
"""``compiled``: the package's defaults with the refinement compiled by Numba (issue 30)."""
WARM_EVERY = 50
"""``warm``, ``compiled_warm``: ``now`` or ``compiled`` with meta-training's guarded warm starts, a cold DP every
this many iterations (``[solver] warm_every``, issue 30). They change only what runs a sequence of DPs (the meta
iterations and ``train.py``); the planning, online and batch figures are ``now``'s and ``compiled``'s."""
SEQUENCES = ("warm", "compiled_warm")
OPTIONS = {}
"""The solver options the meta iterations run with (set by :func:`use_solver`)."""


def available_solvers():
    """:data:`SOLVERS` that this installation runs (``compiled`` needs the optional extra ``.[fast]``)."""
    from torchstack.game.refine_kernel import available
    return tuple(name for name in SOLVERS if not name.startswith("compiled") or available())


def use_solver(name):
    """Make the DP (``game.follower_stage``) call the named leader solver (and the meta iterations run with its
    options, :data:`OPTIONS`); returns that solver."""
    import torchstack.game.fse as game
    import torchstack.game.solver as solver
    OPTIONS.clear()
    if name == "before":
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        import solver_before
        game.solve_leader = solver_before.solve_leader
    elif name in SEQUENCES:  # the DP's cold solves are the package's; the options carry the kernel
        game.solve_leader = solver.solve_leader
        OPTIONS.update(kernel="numba" if name == "compiled_warm" else "torch", warm_every=WARM_EVERY)
        return game.solve_leader
    elif name in ("fast", "compiled"):
        changes = FAST if name == "fast" else COMPILED
        game.solve_leader = lambda A, B, lam, options=solver.LeaderSolverOptions(): solver.solve_leader(
            A, B, lam, dataclasses.replace(options, **changes))
    else:
        game.solve_leader = solver.solve_leader
    return game.solve_leader


def use_solver_fn():
    """The leader solver the DP calls now (set by :func:`use_solver`)."""
    import torchstack.game.fse as game
    return game.solve_leader


def side_by_side(fn, solvers, rounds=2):
    """``{solver: min over rounds of fn()}``, the solvers taking turns within each round (this
    machine's speed drifts within minutes, so figures of one run are compared, never of two)."""
    best = {}
    for _ in range(rounds):
        for name in solvers:
            use_solver(name)
            t = fn()
            best[name] = min(best.get(name, float("inf")), t)
    use_solver("now")
    return best


def paper(args, device):
    from torchstack.config import load_config
    from torchstack.drive.planning.drives import run_episode
    from torchstack.drive.planning.plans import make_plan
    from torchstack.game.scenario import build_tables, state_index
    from torchstack.learn.adaptation import adapt_utility
    from torchstack.learn.data import generate_dataset
    from torchstack.training import fresh_state, train, training_pool

    config = load_config(PAPER)
    tables = build_tables(config.scenario).to(device)
    out = {}
    t0 = time.perf_counter()
    records = generate_dataset(build_tables(config.scenario), config.train.trees_per_type, config.scenario.seed)
    out["data_s"] = time.perf_counter() - t0
    records = records.to(device)
    solvers = available_solvers() if args.solver == "all" else (args.solver,)
    cold_solvers = [n for n in solvers if n not in SEQUENCES] or ["now"]  # for what runs no sequence of DPs

    def record(key, fn, sequence=False):
        for name, v in side_by_side(fn, solvers if sequence else cold_solvers).items():
            out[key if name == "now" else f"{key}_{name}"] = v

    record("meta_iteration_ms_second_order", lambda: meta_iteration_ms(config, tables, records, device, False,
                                                                       args.repeat),
           True)
    record("meta_iteration_ms_first_order", lambda: meta_iteration_ms(config, tables, records, device, True,
                                                                      args.repeat),
           True)
    features = dataclasses.replace(config, train=dataclasses.replace(config.train, model="features"))
    record("meta_iteration_ms_features", lambda: meta_iteration_ms(features, tables, records, device, False,
                                                                   args.repeat),
           True)
    residual = dataclasses.replace(config, train=dataclasses.replace(config.train, model="residual"))
    record("meta_iteration_ms_residual", lambda: meta_iteration_ms(residual, tables, records, device, False,
                                                                   args.repeat),
           True)
    g = torch.Generator().manual_seed(0)
    for n in (90, 1000):
        A = 3 * torch.randn(n, 6, 6, generator=g).to(device)
        B = 3 * torch.randn(n, 6, 6, generator=g).to(device)
        for name, v in side_by_side(lambda: timed(lambda: use_solver_fn()(A, B, 10.0), device, 3),
                                    cold_solvers).items():
            out[f"leader_subproblems_per_s_batch{n}" + ("" if name == "now" else f"_{name}")] = n / v
            if n == 1000:  # issue 30's name for the batch of 1,000
                out["leader_solves_per_s" + ("" if name == "now" else f"_{name}")] = n / v
    model = tables.driver_reward[0]
    record("planning_step_ms", lambda: 1000 * timed(lambda: make_plan(tables, model, 0), device, 5))
    record("online_step_ms", lambda: online_step_ms(device)["online_step_ms"])
    use_solver(args.solver if args.solver != "all" else "now")
    if not args.quick:
        t0 = time.perf_counter()
        records = generate_dataset(build_tables(config.scenario), config.train.trees_per_type, config.scenario.seed)
        records = records.to(device)
        state = fresh_state(config, tables)
        state.params = state.params.to(device)
        state = train(config, tables, records, state, os.path.join(args.tmp, "bench-meta.pt"), progress=False)
        t_train = time.perf_counter()
        pool = training_pool(config, records)
        starts = {0: (0, 0, 0), 1: (0, 1, 0), 2: (0, 0, 0), 3: (0, 1, 0), 4: (0, 1, 0)}
        gen = torch.Generator().manual_seed(1)
        for k in range(5):
            gk = adapt_utility(tables, state.params, pool.of_type(k), config.adapt, gen)
            for model in (gk, state.params, tables.driver_reward[k], None):
                run_episode(tables, make_plan(tables, model, k), k, state_index(config.scenario, starts[k]))
        out["full_pipeline_s"] = time.perf_counter() - t0
        out["full_pipeline_meta_training_s"] = t_train - t0
        common = train_py_args(args.tmp, device)  # `python train.py` itself, each leader solver in turn
        for name in solvers:
            out["train_py_s" + ("" if name == "now" else f"_{name}")] = train_py_s(name, args.tmp, common)
    out["peak_memory_mb"] = peak_mb(device)
    return out


def train_py_args(tmp: str, device) -> list:
    """The options every timed ``python train.py`` gets, its decision trees made in ``tmp`` by a one-iteration
    run first (not timed: the timed runs reload them)."""
    common = ["--no-progress", "--data-dir", os.path.join(tmp, "bench-train-data"), "--logdir",
              os.path.join(tmp, "bench-train-runs"), "--device", str(device)]
    ck = os.path.join(tmp, "bench-train-warm-up.pt")
    if os.path.exists(ck):
        os.remove(ck)
    subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), *common, "--ckpt", ck, "--iters", "1"],
                   check=True, stdout=subprocess.DEVNULL)
    return common


def train_py_s(solver_name: str, tmp: str, common: list) -> float:
    """Wall seconds of ``python train.py`` (the default: residual model, 300 iterations) in a fresh process with
    leader solver ``solver_name`` (:func:`use_solver`) and the options ``common`` (:func:`train_py_args`): what a
    user waits for, start-up included."""
    code = ("import runpy, sys; sys.path.insert(0, {b!r}); import bench; bench.use_solver({n!r}); "
            "sys.argv = ['train.py', *sys.argv[1:]]; runpy.run_path({t!r}, run_name='__main__')").format(
        b=os.path.join(ROOT, "benchmarks"), n=solver_name, t=os.path.join(ROOT, "train.py"))
    ck = os.path.join(tmp, f"bench-train-{solver_name}.pt")
    if os.path.exists(ck):
        os.remove(ck)
    sets = [] if solver_name not in SEQUENCES else ["--set", f"solver.warm_every={WARM_EVERY}"] + (
        ["--set", "solver.kernel=numba"] if solver_name == "compiled_warm" else [])
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code, *common, "--ckpt", ck, *sets], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def contention(tmp: str, iters: int, threads: tuple) -> dict:
    """``python train.py --iters iters`` alone and beside a second copy of itself started with it, for each
    ``--threads`` choice in ``threads`` (``None``: the command's default, ``OMP_NUM_THREADS`` unset): wall seconds of
    each and ``contention_ratio`` = idle seconds / seconds beside the copy (1: no slow-down; docs/performance.md,
    "Threads")."""
    common = train_py_args(tmp, "cpu")
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}

    def command(n, copy):
        ck = os.path.join(tmp, f"bench-contention-{copy}.pt")
        if os.path.exists(ck):
            os.remove(ck)
        return [sys.executable, os.path.join(ROOT, "train.py"), *common, "--ckpt", ck, "--iters", str(iters),
                "--logdir", os.path.join(tmp, f"bench-contention-runs-{copy}")] + (
            [] if n is None else ["--threads", str(n)])

    def wall(n, copies):
        t0 = time.perf_counter()
        procs = [subprocess.Popen(command(n, c), env=env, stdout=subprocess.DEVNULL) for c in range(copies)]
        ends = []
        for proc in procs:
            if proc.wait() != 0:
                raise SystemExit(f"train.py --threads {n} failed (exit {proc.returncode})")
            ends.append(time.perf_counter() - t0)
        return max(ends)

    out = {"contention_iters": iters}
    for n in threads:
        name = "" if n is None else f"_threads{n}"
        idle, beside = wall(n, 1), wall(n, 2)
        out[f"contention_idle_s{name}"] = idle
        out[f"contention_beside_s{name}"] = beside
        out[f"contention_ratio{name}"] = idle / beside
    return out


def online_step_ms(device, drives: int = 3) -> dict:
    """One online step of SPEC 12 (the announcement by the information criterion, the adaptation on
    her rows so far, the next plan), averaged over the steps of ``drives`` drives of type 2 after
    three drives of warm-up (her rows then number about 20-40): the residual model from type 1's
    coefficients, the package's default online options."""
    from torchstack.config import AdaptConfig, OnlineConfig, PlanConfig
    from torchstack.drive.online.assistant import OnlineAssistant
    from torchstack.game.scenario import build_tables, state_index
    from torchstack.learn.features import true_coefficients
    from torchstack.learn.models import driver_model

    tables = build_tables().to(device)
    model = driver_model("residual", tables)
    params = (true_coefficients(tables)[0], torch.zeros_like(tables.leader_reward))
    assistant = OnlineAssistant(tables, model, params, OnlineConfig(), AdaptConfig(), PlanConfig())
    start = state_index(tables.config, (0, 1, 0))
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        assistant.drive(1, start, gen)
    steps, plans = 0, assistant.plans_made
    sync(device)
    t0 = CLOCK()
    for _ in range(drives):
        steps += assistant.drive(1, start, gen).steps
    sync(device)
    return {"online_step_ms": 1000 * (CLOCK() - t0) / max(steps, 1),
            "online_plans_per_step": (assistant.plans_made - plans) / max(steps, 1),
            "online_rows": len(assistant.rows)}


def timed_point(config, device, iters: int, plan_repeat: int, shield: bool = True, **plan_options) -> dict:
    """The figures of one scaling point for ``config``: its trees' generation, ``iters`` meta iterations of its
    model and ``plan_repeat`` plans (shielded where ``shield``, as ``plan.shield = "keep"``; ``make_plan``'s
    ``plan_options``) over every state, each also per state, and the peak memory."""
    from torchstack.drive.planning.plans import make_plan
    from torchstack.game.layouts import Road
    from torchstack.game.scenario import build_tables
    from torchstack.learn.data import generate_dataset
    tables = build_tables(config.scenario)
    t0 = time.perf_counter()
    records = generate_dataset(tables, config.train.trees_per_type, config.scenario.seed)
    data_s = time.perf_counter() - t0
    tables, records = tables.to(device), records.to(device)
    ms = meta_iteration_ms(config, tables, records, device, False, iters)
    allowed = Road(tables).shield(0) if shield else None  # the default plan: shielded (plan.shield = "keep")
    plan_ms = 1000 * timed(lambda: make_plan(tables, tables.driver_reward[0], 0, allowed=allowed, **plan_options),
                           device, plan_repeat)
    S = tables.num_states
    return {"states": S, "data_s": data_s, "meta_iteration_ms": ms, "meta_iteration_us_per_state": 1000 * ms / S,
            "plan_ms": plan_ms, "plan_us_per_state": 1000 * plan_ms / S, "iterations_timed": iters,
            "peak_memory_mb": peak_mb(device)}


def scale_point(states, types, iters, device):
    """One scaling point (run in its own process so that its peak memory is its own)."""
    from torchstack.config import Config
    sc = generated_scenario(states, types)
    config = dataclasses.replace(Config(scenario=sc), train=dataclasses.replace(Config().train, trees_per_type=60,
                                                                                model="tabular"),
                                 adapt=dataclasses.replace(Config().adapt, held_out_trees=10)).validate()
    return {"types": types, **timed_point(config, device, iters, 2)}


def config_point(path: str, device, repeat: int = 2) -> dict:
    """The default path on a scenario file (``paper``: the defaults): one meta iteration of its own model (60 trees
    a type) and one plan of the default planner (the shield on her keep, the value beyond the horizon over
    ``terminal_stages``), each over every state; run in its own process so that its peak memory is its own."""
    from torchstack.config import load_config, terminal_stages
    config = load_config(None if path == "paper" else path)
    config = dataclasses.replace(config, train=dataclasses.replace(config.train, trees_per_type=60)).validate()
    stages = terminal_stages(config.plan, config.scenario)
    row = timed_point(config, device, repeat, 1, config.plan.shield == "keep", terminal=config.plan.terminal_value,
                      terminal_stages=stages)
    return {"config": path, "model": config.train.model, "terminal_stages": stages, **row}


DIST_POINTS = ((1200, 50), (10080, 20))


def dist_point(states, types, iters, device):
    """One point of the distributed column, run by every process of a torchrun launch: ms per
    meta iteration, communication ms per iteration, each rank's peak memory, the planner DP's
    time, and whether the sharded planner DP and adaptation equal those of one process."""
    import dataclasses

    from torchstack.config import Config
    from torchstack.drive.planning.plans import make_plan
    from torchstack.game.distributed import LOCAL, from_environment, shutdown
    from torchstack.game.scenario import build_tables
    from torchstack.learn.adaptation import adapt_parameters
    from torchstack.learn.data import Records, generate_trees
    from torchstack.learn.models import TabularModel
    from torchstack.training import training_pool
    parallel = from_environment(device)
    sc = generated_scenario(states, types)
    config = dataclasses.replace(Config(scenario=sc), train=dataclasses.replace(Config().train, trees_per_type=60,
                                                                                model="tabular"),
                                 adapt=dataclasses.replace(Config().adapt, held_out_trees=10, iterations=1)).validate()
    tables = build_tables(sc)
    gen = torch.Generator().manual_seed(sc.seed)  # small chunks: the data's peak memory stays below the DP's
    records = Records.cat([generate_trees(tables, k, 60, gen, chunk=8) for k in range(types)])
    tables, records = tables.to(device), records.to(device)
    step = meta_stepper(config, tables, records, device, parallel=parallel)
    step()
    sync(device)
    parallel.comm_seconds = 0.0
    t0 = time.perf_counter()
    for _ in range(iters):
        step()
    sync(device)
    ms = 1000 * (time.perf_counter() - t0) / iters
    comm_ms = 1000 * parallel.comm_seconds / iters
    t0 = time.perf_counter()
    plan = make_plan(tables, tables.driver_reward[0], 0, parallel=parallel)
    plan_ms = 1000 * (time.perf_counter() - t0)
    peak = peak_mb(device)
    equal = None
    if parallel.world_size > 1 and states <= 2000:  # the same as one process, checked here at the small point
        local = make_plan(tables, tables.driver_reward[0], 0)
        pool = training_pool(config, records).of_type(0)
        model = TabularModel(tables)
        ad = [adapt_parameters(model, tables.leader_reward, pool, config.adapt, torch.Generator().manual_seed(3),
                               parallel=p) for p in (parallel, LOCAL)]
        equal = bool(torch.equal(plan.leader_policy, local.leader_policy) and torch.equal(ad[0], ad[1]))
    row = {"rank": parallel.rank, "peak_memory_mb": peak, "meta_iteration_ms": ms, "comm_ms": comm_ms,
           "planning_dp_ms": plan_ms}
    rows = [row]
    if parallel.world_size > 1:
        rows = [None] * parallel.world_size
        parallel.dist.all_gather_object(rows, row)
    if parallel.is_writer:
        print(json.dumps({"states": sc.num_states, "types": types, "processes": parallel.world_size,
                          "iterations_timed": iters, "meta_iteration_ms": max(r["meta_iteration_ms"] for r in rows),
                          "comm_ms_per_iteration": max(r["comm_ms"] for r in rows),
                          "planning_dp_ms": max(r["planning_dp_ms"] for r in rows),
                          "peak_memory_mb_per_rank": [r["peak_memory_mb"] for r in rows],
                          "sharded_equals_one_process": equal}))
    shutdown(parallel)


def distributed_column(args):
    """``--scale --distributed``: each point with 1 and 2 processes (1 thread each), via torchrun."""
    rows = []
    for pt in args.dist_points.split(";"):
        for n in (1, 2):
            cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={n}", __file__,
                   "--dist-point", pt, "--device", args.device, "--scale-iters", str(args.scale_iters)]
            r = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
            if r.returncode != 0:  # torchrun's own summary ends with a rule: name the workers' error
                sys.stderr.write(r.stderr[-8000:])
                from torchstack.game.distributed import root_cause
                raise SystemExit(f"distributed point {pt} with {n} processes failed: {root_cause(r.stderr)}")
            row = json.loads(r.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(f"S={row['states']:>6}  types={row['types']:>3}  processes={n}  meta iteration "
                  f"{row['meta_iteration_ms']:8.1f} ms (communication {row['comm_ms_per_iteration']:6.1f} ms)  "
                  f"planner DP {row['planning_dp_ms']:8.1f} ms  peak per rank "
                  + ", ".join(f"{m:.0f}" for m in row["peak_memory_mb_per_rank"]) + " MB"
                  + ("" if row["sharded_equals_one_process"] is None else
                     f"  sharded = one process: {row['sharded_equals_one_process']}"), flush=True)
    return rows


def env_throughput(steps: int = 200_000, figure: str | None = None) -> dict:
    """Steps/s of the gymnasium environment (torchstack/drive/envs/) for random actions on one thread:
    the env itself, through ``gymnasium.make`` (with its checker wrappers), gymnasium's SyncVectorEnv
    of 16 envs, and the numpy vector form for batches of 16 and 256 drivers; and the time of one
    announcement (the driver's best-response DP). Optionally a bar chart of the steps/s."""
    import gymnasium
    import numpy as np

    import torchstack.drive.envs as tenv
    from torchstack.game.scenario import build_tables
    torch.set_num_threads(1)
    tables = build_tables()

    def single(env, n):
        env.reset(seed=0)
        env.action_space.seed(0)
        t0 = time.perf_counter()
        for _ in range(n):
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            if term or trunc:
                env.reset()
        return n / (time.perf_counter() - t0)

    def vector(venv, n):
        venv.reset(seed=0)
        rng = np.random.default_rng(0)
        acts = rng.integers(6, size=(max(1, n // venv.num_envs), venv.num_envs))
        t0 = time.perf_counter()
        for a in acts:
            venv.step(a)
        return acts.size / (time.perf_counter() - t0)

    out = {}
    for driver in ("sample", "argmax"):
        env = tenv.AssistiveDrivingEnv(driver_type=3, driver=driver, start="random", tables=tables)
        out[f"env ({driver} driver)"] = single(env, steps)
    out["gymnasium.make (sample driver)"] = single(
        gymnasium.make(tenv.ENV_ID, driver_type=3, driver="sample", start="random"), steps)
    sync_env = gymnasium.make_vec(tenv.ENV_ID, num_envs=16, vectorization_mode="sync", driver_type=3,
                                  driver="sample", start="random")
    out["SyncVectorEnv x16 (sample driver)"] = vector(sync_env, steps // 2)
    for n in (16, 256):
        venv = tenv.AssistiveDrivingVectorEnv(num_envs=n, driver_types=[1 + i % 5 for i in range(n)],
                                              driver="sample", tables=tables)
        out[f"vector form x{n} (sample driver, 5 types)"] = vector(venv, steps * (1 if n == 16 else 5))
    rows = {k: round(v) for k, v in out.items()}
    plan = tenv.StackelbergAssistant(tables, tables.driver_reward[2]).leader_policy
    env = tenv.AssistiveDrivingEnv(driver_type=3, tables=tables)
    t0 = time.perf_counter()
    for _ in range(20):
        env.announce(plan)
    res = {"env_threads": torch.get_num_threads(), "env_steps_per_s": rows,
           "announce_ms": round((time.perf_counter() - t0) / 20 * 1e3, 3)}
    if figure:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(7, 3.2))
        names = list(rows)
        ax.barh(range(len(names)), [rows[k] for k in names], color="tab:blue")
        ax.axvline(20_000, color="k", ls="--", lw=1, label="target 20,000 steps/s")
        ax.set_yticks(range(len(names)), names, fontsize=8)
        ax.invert_yaxis()
        ax.set_xscale("log")
        ax.set_xlabel("env steps per second (random actions, one thread)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(figure, dpi=110)
        plt.close(fig)
    return res


def traffic_planning(repeat: int = 5) -> dict:
    """ms per planning step on the paper's road without traffic (``make_plan``) and with traffic on roads
    of 10 to 60 positions (SPEC 14, issue 26): a plan with its per-stage tables and her answer, on the
    states reachable from the car within the horizon (one drive's step) and over every state."""
    import dataclasses

    from torchstack.config import ScenarioConfig
    from torchstack.drive.planning.plans import make_plan, traffic_plan
    from torchstack.game.layouts import Road, driver_coefficients
    from torchstack.game.scenario import build_tables, state_index

    def road(P):
        obstacles = tuple((p + 10 * k, y) for k in range((P + 9) // 10) for p, y in ((3, 0), (4, 1), (8, 1))
                          if p + 10 * k < P - 1)
        cars = tuple((p + 10 * k, y, v) for k in range((P + 9) // 10) for p, y, v in ((1, 2, 1), (6, 0, 1))
                     if p + 10 * k < P - 1)
        return dataclasses.replace(ScenarioConfig(), positions=P, goal=(P - 1, 0, 0), obstacles=obstacles, traffic=cars)
    out = {}
    t = build_tables()
    out["planning_step_ms_paper_road"] = 1000 * _best_of(lambda: make_plan(t, t.driver_reward[2], 2, terminal="team"),
                                                         repeat)
    for P in (10, 20, 40, 60):
        sc = road(P)
        tt = build_tables(sc)
        w = driver_coefficients(tt, 2)
        steps = iter(range(10 ** 6))  # a new episode step each time: nothing cached between them

        def every_state():
            traffic_plan(Road(tt), tt.driver_reward[2], w, 2, next(steps), terminal="team")

        def reachable_only():  # one drive's step (adapt.py): the plan on the states reachable from x
            traffic_plan(Road(tt), tt.driver_reward[2], w, 2, next(steps), terminal="team", at=x)
        x = int(state_index(sc, (P // 2, 1, 1)))
        out[f"planning_step_ms_traffic_P{P}_all_states"] = 1000 * _best_of(every_state, repeat)
        out[f"planning_step_ms_traffic_P{P}"] = 1000 * _best_of(reachable_only, repeat)
    return out


def _best_of(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def point_in_process(argv: list, what: str) -> dict:
    """The JSON row that this script prints as its last line when run with ``argv`` in a process of its own (so
    that each point's peak memory is its own); ``what`` names it in the one line of a failure."""
    r = subprocess.run([sys.executable, __file__, *argv], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"{what} failed: {r.stderr.strip().splitlines()[-1]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--quick", action="store_true", help="skip the full pipeline")
    p.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                   help="time the figures of the paper's scenario by wall clock (default) or by this process's "
                        "CPU time (a shared machine; set OMP_NUM_THREADS=1)")
    p.add_argument("--solver", choices=("all",) + SOLVERS, default="all",
                   help="leader solver: before (issue 20's baseline, benchmarks/solver_before.py), now (the "
                        "package's defaults), fast (float32 grid, tolerance 1e-9), compiled (the defaults with the "
                        "refinement compiled by Numba, [solver] kernel = 'numba'), warm / compiled_warm (now / "
                        "compiled with meta-training's warm starts, [solver] warm_every = 50), or all side by side "
                        "(default; the full pipeline uses now unless told)")
    p.add_argument("--repeat", type=int, default=20, help="meta iterations timed (default 20)")
    p.add_argument("--scale", action="store_true", help="scaling mode")
    p.add_argument("--profile", action="store_true", help="where the time of a meta iteration goes (cProfile)")
    p.add_argument("--scale-points", default=";".join(f"{s},{t}" for s, t in SCALE_POINTS),
                   help="states,types pairs, e.g. '90,5;1200,50'")
    p.add_argument("--scale-iters", type=int, default=100, help="meta iterations per scaling point (default 100)")
    p.add_argument("--scale-configs", metavar="FILE,...",
                   help="scaling on scenario files (paper: the defaults): the default path's meta iteration and plan")
    p.add_argument("--config-point", help=argparse.SUPPRESS)
    p.add_argument("--point", help=argparse.SUPPRESS)
    p.add_argument("--distributed", action="store_true",
                   help="with --scale: the distributed column (1 and 2 torchrun processes, 1 thread each)")
    p.add_argument("--dist-points", default=";".join(f"{s},{t}" for s, t in DIST_POINTS),
                   help="states,types pairs of the distributed column (default '1200,50;10080,20')")
    p.add_argument("--dist-point", help=argparse.SUPPRESS)
    p.add_argument("--tmp", default="/tmp")
    p.add_argument("--traffic", action="store_true", help="the planning step among traffic as the road grows (SPEC 14)")
    p.add_argument("--env", action="store_true", help="steps/s of the gymnasium environment (torchstack/drive/envs/)")
    p.add_argument("--env-steps", type=int, default=200_000, help="random steps timed per env variant (--env)")
    p.add_argument("--env-figure", help="with --env: save a bar chart of the steps/s to this PNG")
    p.add_argument("--contention", action="store_true",
                   help="python train.py alone and beside a second copy of itself (contention_ratio: idle / beside)")
    p.add_argument("--contention-iters", type=int, default=40, help="meta iterations of each timed train.py (40)")
    p.add_argument("--contention-threads", default="default,2",
                   help="--threads choices compared, 'default' for none given (default 'default,2')")
    args = p.parse_args()
    torch.set_default_dtype(torch.float64)
    device = torch.device(args.device)
    global CLOCK
    CLOCK = time.process_time if args.clock == "cpu" else time.perf_counter
    if args.config_point:
        print(json.dumps(config_point(args.config_point, device)))
        return
    if args.point:
        s, t = map(int, args.point.split(","))
        print(json.dumps(scale_point(s, t, args.scale_iters, device)))
        return
    if args.dist_point:
        s, t = map(int, args.dist_point.split(","))
        dist_point(s, t, args.scale_iters, device)
        from torchstack.cli import end_worker
        end_worker(0)  # as the commands do (torchstack.cli.run_main): no finalization with gloo's threads alive
        return
    info = {"device": str(device), "clock": args.clock, "machine": platform.machine(), "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
            "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None}
    if args.traffic:
        res = traffic_planning()
        for k, v in res.items():
            print(f"{k:>42}: {v:,.1f} ms")
        print(json.dumps({**info, **res}))
        return
    if args.contention:
        choices = tuple(None if c == "default" else int(c) for c in args.contention_threads.split(","))
        res = contention(args.tmp, args.contention_iters, choices)
        for k, v in res.items():
            print(f"{k:>42}: {v:,.2f}")
        print(json.dumps({**info, **res}))
        return
    if args.env:
        res = env_throughput(args.env_steps, args.env_figure)
        for k, v in res["env_steps_per_s"].items():
            print(f"{k:>42}: {v:,} steps/s")
        print(f"{'announce (her best-response DP)':>42}: {res['announce_ms']:.2f} ms")
        print(json.dumps({**info, **res}))
        return
    if args.scale_configs:
        rows = []
        for path in args.scale_configs.split(","):
            row = point_in_process(["--config-point", path, "--device", args.device], f"scale config {path}")
            rows.append(row)
            print(f"{path}: S={row['states']:>5} ({row['model']})  meta iteration {row['meta_iteration_ms']:8.1f} ms "
                  f"({row['meta_iteration_us_per_state']:6.1f} us a state)  plan {row['plan_ms']:8.1f} ms "
                  f"({row['plan_us_per_state']:6.1f} us a state, {row['terminal_stages']} stages beyond the "
                  f"horizon)  peak {row['peak_memory_mb']:7.0f} MB", flush=True)
        print(json.dumps({**info, "scale_configs": rows}))
        return
    if args.scale and args.distributed:
        print(json.dumps({**info, "distributed": distributed_column(args)}))
        return
    if args.scale:
        rows = []
        for pt in args.scale_points.split(";"):
            row = point_in_process(["--point", pt, "--device", args.device, "--scale-iters", str(args.scale_iters)],
                                   f"scale point {pt}")
            rows.append(row)
            print(f"S={row['states']:>5}  types={row['types']:>3}  data {row['data_s']:6.1f} s  "
                  f"meta iteration {row['meta_iteration_ms']:8.1f} ms ({row['meta_iteration_us_per_state']:6.1f} us "
                  f"a state)  plan {row['plan_ms']:8.1f} ms ({row['plan_us_per_state']:6.1f} us a state)  "
                  f"peak {row['peak_memory_mb']:7.0f} MB  "
                  f"({row['iterations_timed']} iterations)", flush=True)
        print(json.dumps({**info, "scale": rows}))
        return
    if args.profile:
        from torchstack.config import load_config
        from torchstack.game.scenario import build_tables
        from torchstack.learn.data import generate_dataset
        config = load_config(PAPER)
        records = generate_dataset(build_tables(config.scenario), config.train.trees_per_type, config.scenario.seed)
        rows = profile(config, build_tables(config.scenario).to(device), records.to(device), device, args.repeat)
        for k, v in rows.items():
            print(f"{k:<80} {v:8.2f} ms")
        print(json.dumps({**info, "profile_ms_per_iteration": rows}))
        return
    out = paper(args, device)
    if args.solver == "all":
        others = [name for name in SOLVERS if name != "now"]
        for k, v in out.items():
            if k.endswith(tuple(f"_{o}" for o in others)):
                continue
            side = ""
            before = out.get(f"{k}_before")
            for other, w in [("now", v)] + [(o, out.get(f"{k}_{o}")) for o in others if o != "before"]:
                if before and w:  # speed-up over the solver before issue 20
                    side += f"   {other}: {before / w if 'per_s' not in k else w / before:.2f}x"
            extra = "".join(f"   {o}: {out[f'{k}_{o}']:,.2f}" for o in others if f"{k}_{o}" in out)
            print(f"{k:>42}: {v:,.2f}{extra}{'   (speed-up over before:' + side + ')' if side else ''}")
    else:
        for k, v in out.items():
            print(f"{k:>42}: {v:,.2f}")
    print(json.dumps({**info, **out}))


if __name__ == "__main__":
    main()
