"""Meta-learning from the recorded drives of several people (SPEC 16): the MAML of SPEC 6 and 10 on
drive rows, one task per person.

A drive row is one decision of hers: at state x the assistant announced u (stage 0 of the plan it had
made, :mod:`torchstack.drive.pilot.recording`) and she answered b. Its composite is
B_n = g_hat(x_n) + gamma V^F_1(f(x_n, ., .)), her continuation from her softmax DP against the plan she
answered (:func:`~torchstack.learn.rows.row_continuations`, SPEC 12), computed under the current meta
model and held fixed while the parameters move, as SPEC 6 holds V^F fixed. No leader subproblem is
solved: the plans are hers to answer, recorded.

Each iteration draws ``train.tasks_per_batch`` people uniformly with replacement (SPEC 6's tasks, one
per person); each drawn person's rows are split (seeded) into training and test rows by drives, in the
proportion of SPEC 6's trees (``train_trees : test_trees``), or by rows where she has one drive; the
MAML step is :func:`torchstack.learn.features.maml_rows_step`, the one of the trees.

Pure functions of tensors and a generator; reading the files is the shell's (``train.py --drives``).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .data import Records
from .features import maml_rows_step, row_losses, rows_of
from .rows import row_continuations


@dataclass(frozen=True)
class DriveData:
    """The rows of J people's drives, concatenated: ``rows`` (:class:`Records`: ``driver_type`` the person
    0..J-1, ``tree`` her drive from 0, ``t`` 0: each row answers stage 0 of its plan), ``plans [P, T, S, mL]``
    (every person's plans) and ``which [N]`` (each row's plan)."""

    rows: Records
    plans: torch.Tensor
    which: torch.Tensor
    people: int

    def of_person(self, j: int) -> torch.Tensor:
        """``[n]`` the indices of person j's rows, in recorded order."""
        return (self.rows.driver_type == j).nonzero().flatten()


def drive_data(recordings: list, device=None) -> DriveData:
    """:class:`DriveData` of several people's recordings (:class:`~torchstack.drive.pilot.recording.Recording`,
    one per person, in this order), through :meth:`~Recording.loss_rows`."""
    cols, plans, offset = [], [], 0
    for j, rec in enumerate(recordings):
        P, _, which, leader, action, state = rec.loss_rows(device)
        drive = rec.rows["drive"].to(state.device) - 1
        cols.append((torch.full_like(drive, j), drive, torch.zeros_like(drive), state, leader, action.argmax(-1),
                     which + offset))
        plans.append(P)
        offset += P.shape[0]
    cat = [torch.cat(c) for c in zip(*cols)]
    return DriveData(Records(*cat[:6]), torch.cat(plans), cat[6], len(recordings))


def split_rows(data: DriveData, people: list, fraction: float, generator: torch.Generator) -> tuple[list, list]:
    """Per drawn person, in order, the indices of her training and of her test rows: a share ``fraction`` of her
    drives (at least one, and one fewer than all) train and the others test; with one drive her rows alike;
    a single row trains only (a task without test rows is tested on its training rows, SPEC 6)."""
    train, test = [], []
    for j in people:
        idx = data.of_person(int(j))
        unit = data.rows.tree[idx]
        if torch.unique(unit).numel() < 2:
            unit = torch.arange(idx.numel(), device=idx.device)
        units = torch.unique(unit)
        n = units.numel()
        k = min(max(round(n * fraction), 1), max(n - 1, 1))
        first = units[torch.randperm(n, generator=generator).to(units.device)[:k]]
        mask = torch.isin(unit, first)
        train.append(idx[mask])
        test.append(idx[~mask])
    return train, test


def continuations(tables, utility: torch.Tensor, data: DriveData, index: torch.Tensor, sigma=None) -> torch.Tensor:
    """``[n, mL, mF]`` gamma V^F_1(f(x, ., .)) of the rows ``index`` under ``utility``, each against its plan
    (``sigma``: her engagement as the model has it, SPEC 17; default the scenario's sigma)."""
    used, which = torch.unique(data.which[index], return_inverse=True)
    return row_continuations(tables, utility, tables.config.lam, data.plans[used], which, data.rows.state[index],
                             sigma=sigma)


def _packed(features, tables, data: DriveData, tasks: list, cont: tuple):
    """rows_of's padded rows of the tasks (index tensors), with each row's own continuation ``cont`` (per task)."""
    recs = [data.rows.select(i) for i in tasks]
    rows, count, _ = rows_of(features, tables, recs, {0: tables.terminal_reward.new_zeros(tables.num_states)})
    c = rows[1].clone()
    for j, cj in enumerate(cont):
        c[j, :cj.shape[0]] = cj
    return recs, ((rows[0], c, *rows[2:]), count)


def drive_batch(model, tables, params, data: DriveData, train: list, test: list):
    """The tasks' training and test rows in :func:`~torchstack.learn.features.rows_of`'s layout, their
    continuations under the model ``params`` (detached). Returns ``(records per task, train rows, test rows)``,
    each rows ``(rows, count [J])``."""
    g = model.utility(params).detach()
    index = torch.cat([*train, *test])
    cont = continuations(tables, g, data, index, model.sigma(params)).split([len(i) for i in (*train, *test)])
    recs, tr = _packed(model.features, tables, data, train, cont[:len(train)])
    _, te = _packed(model.features, tables, data, test, cont[len(train):])
    return recs, tr, te


def drives_meta_iteration(model, tables, params, data: DriveData, train: list, test: list, alpha, beta,
                          first_order: bool = False, watch=(), batch=None):
    """One MAML step of a structured model (``model``: features or residual) on drive rows: ``train[j]``,
    ``test[j]`` the row indices of task j (:func:`split_rows`). ``batch``: :func:`drive_batch`'s rows, made
    under other parameters (default: under ``params``). Returns ``(params, MetaStats)``; ``loss_per_type`` is per
    person (0-based)."""
    recs, tr, te = batch or drive_batch(model, tables, params, data, train, test)
    f, lam = model.features, tables.config.lam

    def per_row(p, rows):
        return row_losses(p, *rows[:4], rows[5], f, lam, rows[6])
    return maml_rows_step(model.structure.loss(f, lam), per_row, params, recs, tr, te, alpha, beta, first_order,
                          watch, model.structure)


def train_share(train_cfg) -> float:
    """The share of a person's drives that train in each task: SPEC 6's trees, train_trees : test_trees."""
    return train_cfg.train_trees / (train_cfg.train_trees + train_cfg.test_trees)


# On drive rows the residual model's steps on r are ``train.residual_alpha`` and ``residual_beta`` times
# ``train.drives_residual_scale`` (default 0.1). A task's loss is the mean over its rows, and a person's few
# rows (tens, against about 180 decisions in SPEC 6's ten training trees) sit at few states, so each entry of r takes a
# step about ten times as long as on
# trees: at the trees' step sizes (10, 10) the meta-training from drives diverges (post-inner-step test loss
# 12.5 -> 546 in 60 iterations, 10 simulated people), at a tenth of them it falls (0.67 -> 0.29; docs/results.md).


def drive_steps(model, train_cfg) -> tuple:
    """(alpha, beta, iterations) of meta-learning from drives: the model's, r's steps scaled by
    ``train.drives_residual_scale``."""
    alpha, beta, total = model.steps(train_cfg)
    if model.kind != "residual":
        return alpha, beta, total
    scaled = lambda a: (a[0], a[1] * train_cfg.drives_residual_scale)  # noqa: E731  (the core's (w, r) steps)
    if model.engaged:  # ((core's), s's) (SPEC 17)
        return (scaled(alpha[0]), alpha[1]), (scaled(beta[0]), beta[1]), total
    return scaled(alpha), scaled(beta), total


def drives_iterate(model, tables, data: DriveData, train_cfg):
    """``iterate(params, generator, watch)`` for :func:`torchstack.training.train`: ``train.tasks_per_batch``
    people drawn uniformly with replacement, each one task with her rows split by :func:`split_rows`."""
    alpha, beta, _ = drive_steps(model, train_cfg)

    def iterate(params, generator, watch):
        people = torch.randint(data.people, (train_cfg.tasks_per_batch,), generator=generator).tolist()
        tr, te = split_rows(data, people, train_share(train_cfg), generator)
        return drives_meta_iteration(model, tables, params, data, tr, te, alpha, beta, train_cfg.first_order, watch)
    return iterate


def drives_test_loss(model, tables, params, data: DriveData, train_cfg, generator: torch.Generator) -> float:
    """The post-inner-step test loss of every person once (mean over them), on a split drawn from ``generator``:
    what a meta iteration measures, without its update."""
    alpha = drive_steps(model, train_cfg)[0]
    tr, te = split_rows(data, range(data.people), train_share(train_cfg), generator)
    return drives_meta_iteration(model, tables, params, data, tr, te, alpha, 0.0)[1].loss
