"""Assistants built from checkpoints: a checkpoint's driver model, optionally adapted to one type."""
from __future__ import annotations

import dataclasses

import torch

from .checkpoint import load_checkpoint
from .config import Config
from .drive.envs.assistant import StackelbergAssistant, adaptation_rows
from .game.scenario import build_tables
from .game.solver import LeaderSolverOptions
from .learn.adaptation import adapt_parameters
from .learn.models import model_of
from .training import load_or_generate_data, training_pool


def load_assistant(path: str, driver_type: int | None = None, adapt: bool = False, data_dir: str = "data",
                   seed: int | None = None, config: Config | None = None, cls=StackelbergAssistant,
                   **kwargs) -> StackelbergAssistant:
    """An assistant with a checkpoint's driver model (any model: ``driver_model(ck["model"], tables)
    .utility(ck["params"])``); with ``adapt``, first adapted to driver type ``driver_type`` (1..N)
    by Alg. 3 on her decision trees (from ``data_dir``, made there if missing), with
    ``seed`` (default: the scenario's). ``config``: the checkpoint's own if None (its ``solver``
    table gives the leader solver's settings unless ``options`` is passed). The result's
    ``config`` and ``tables`` are what to build the env with; ``cls``: the assistant's class.
    Under ``adapt.plan_choice = "guarded"`` (adaptation that does not hurt, :mod:`torchstack.drive.planning.choice`)
    the adapted
    assistant plans with the model on the path from the meta to the adapted one whose plan the adapted
    model expects most of; the result's ``plan_kappa`` says how far along (1: the adapted model; None: no
    choice was made), its ``params`` are the adapted ones."""
    ck = load_checkpoint(path)
    config = ck["config"] if config is None else config
    # her trees are drawn on the road she drives, not on the random layouts of meta-training (as the commands do)
    config = dataclasses.replace(config, layouts=dataclasses.replace(config.layouts, count=0))
    tables = build_tables(config.scenario)
    model = model_of(config, tables)
    params = ck["params"]
    options = LeaderSolverOptions.from_config(config.solver)
    rows = 0
    if adapt:
        if driver_type is None or not 1 <= int(driver_type) <= config.scenario.num_types:
            raise ValueError(f"driver_type {driver_type!r}: adaptation needs a type 1..{config.scenario.num_types}")
        records, _, _ = load_or_generate_data(config, tables, data_dir)
        pool = training_pool(config, records).of_type(int(driver_type) - 1)
        gen = torch.Generator().manual_seed(config.scenario.seed if seed is None else seed)
        rows = adaptation_rows(pool, config.adapt, gen)
        params = adapt_parameters(model, params, pool, config.adapt, gen, options)
    plan_params, kappa = params, ck.get("plan_kappa")
    if adapt and config.adapt.plan_choice == "guarded" and not config.scenario.traffic:  # one plan serves the drive
        from .drive.planning.choice import guarded_plan
        kappa, plan_params, _ = guarded_plan(tables, model, ck["params"], params, int(driver_type) - 1, config, options)
    kwargs.setdefault("options", options)
    kwargs.setdefault("shield", config.plan.shield == "keep")  # SPEC 19: on by default
    kwargs.setdefault("tremble", config.plan.tremble)
    if config.scenario.traffic:  # it sees the vehicles with the coefficients it learned
        kwargs.setdefault("coefficients", model.coefficients(params))
    kwargs.setdefault("sigma", model.sigma(plan_params))  # a model that learns her engagement plans with its s_t
    utility = model.utility(plan_params)
    if not adapt and kappa is not None and kappa < 1:  # an adapted checkpoint whose guarded plan is another model's
        utility = ck["plan_utility"]
        kwargs["sigma"] = tuple(float(s) for s in ck["plan_sigma"])
    assistant = cls(tables, utility, **kwargs)
    assistant.config, assistant.params, assistant.adaptation_rows = config, params, rows
    assistant.plan_kappa = kappa
    return assistant
