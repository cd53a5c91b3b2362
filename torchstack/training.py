"""The meta-training loop (a shell around :func:`torchstack.learn.meta.meta_iteration`).

Owns the seeded generator, batch sampling, TensorBoard scalars, the progress bar, periodic and
final checkpoints, Ctrl-C handling and the numerical guard. Resuming restores the utility and
the generator state, so an interrupted and resumed CPU run ends bit-identical to a straight one.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import torch

from .checkpoint import data_path, load_records, model_checkpoint, save_atomic, save_records
from .config import Config
from .game.distributed import LOCAL
from .game.layouts import draws_on_roads, training_roads
from .game.scenario import Tables, state_index
from .game.solver import LeaderSolverOptions
from .game.warm import COLD, WarmStarts
from .learn.data import Records, TreeIndex, generate_dataset
from .learn.models import model_of, params_finite, params_to

WATCHED = ((0, 0, 0), (0, 2, 0))
"""States whose loss is logged on its own (paper Fig. 2a)."""


class NonFiniteError(RuntimeError):
    """A loss or the utility became NaN or infinite."""


class Interrupted(RuntimeError):
    """Training was interrupted (Ctrl-C); a checkpoint was saved."""


def load_or_generate_data(config: Config, tables: Tables, folder: str = "data",
                          parallel=LOCAL) -> tuple[Records, str, bool]:
    """The trees of every type for this config: reloaded from ``folder`` if made before, else
    generated and saved. Returns ``(records, path, reloaded)``. With several processes the
    writing one makes the file and the others wait for it and read it."""
    path = data_path(folder, config)
    if not parallel.is_writer:
        parallel.barrier()
        return load_records(path, config), path, True
    reloaded = os.path.isfile(path)
    if reloaded:
        records = load_records(path, config)
    else:
        roads = training_roads(config, tables) if draws_on_roads(config) else None
        records = generate_dataset(tables, config.train.trees_per_type, config.scenario.seed,
                                   config.train.driver_action, roads, config.layouts.start_steps)
        save_records(path, records, config)
    parallel.barrier()
    return records, path, reloaded


def training_pool(config: Config, records: Records) -> Records:
    """The trees meta-learning and adaptation may use: all but the last ``adapt.held_out_trees``
    of each type, which are kept for held-out evaluation."""
    return records.select(records.tree < config.train.trees_per_type - config.adapt.held_out_trees)


def held_out(config: Config, records: Records) -> Records:
    return records.select(records.tree >= config.train.trees_per_type - config.adapt.held_out_trees)


@dataclass
class TrainState:
    """Everything a resumed run needs."""

    params: torch.Tensor | tuple
    """The meta parameters of the driver model: the tabular utility ``[S, mL, mF]``, w ``[6]`` or
    the residual model's ``(w, r)``."""
    generator: torch.Generator
    iteration: int = 0
    history: list = field(default_factory=list)
    warm: dict | None = None
    """The leader solver's warm starts after the last iteration (``[solver] warm_every``; a
    :class:`~torchstack.game.warm.WarmStarts` state), so that a resumed run solves as the uninterrupted one."""

    def checkpoint(self, config: Config, model, world_size: int = 1) -> dict:
        return model_checkpoint("meta", config, model, self.params, iteration=self.iteration,
                                rng_state=self.generator.get_state(), history=list(self.history),
                                world_size=world_size, warm_starts=self.warm)


def fresh_state(config: Config, tables: Tables) -> TrainState:
    gen = torch.Generator().manual_seed(config.scenario.seed)
    return TrainState(model_of(config, tables).initial(config.train, gen), gen)


def state_from_checkpoint(ck: dict, device) -> TrainState:
    gen = torch.Generator()
    gen.set_state(ck["rng_state"])
    return TrainState(params_to(ck["params"], device), gen, int(ck["iteration"]), list(ck.get("history", [])),
                      ck.get("warm_starts"))


def _on_road(scenario, s) -> bool:
    return s[0] < scenario.positions and s[1] < scenario.lanes and s[2] < scenario.velocities


def sample_batch(config: Config, pool: TreeIndex, generator: torch.Generator):
    """Alg. 1, line 4 and 6: tasks drawn from mu with replacement; for each, disjoint training and
    test trees of that type (trees drawn on roads: of that type on one road at one start step, drawn
    uniformly among those it has). ``pool``: the training pool's :class:`TreeIndex`."""
    tc = config.train
    probs = torch.tensor(config.scenario.type_probs, dtype=torch.float64)
    types = torch.multinomial(probs, tc.tasks_per_batch, replacement=True, generator=generator).tolist()
    n_pool = config.train.trees_per_type - config.adapt.held_out_trees
    train, test = [], []
    for k in types:
        if draws_on_roads(config):  # a task is a driver on one road at one start step (SPEC 14, "Layouts")
            sites = pool.sites(k)
            trees = pool.trees_at(k, sites[int(torch.randint(len(sites), (), generator=generator))])
            perm = trees[torch.randperm(trees.numel(), generator=generator)]
        else:
            perm = torch.randperm(n_pool, generator=generator)
        train.append(pool.of_trees(k, perm[: tc.train_trees]))
        test.append(pool.of_trees(k, perm[tc.train_trees: tc.train_trees + tc.test_trees]))
    return types, train, test


def step_size_names(value, engaged: bool) -> list:
    """``[(suffix, step size)]`` of a model's step sizes: one (``""``), w's and r's (``_w``, ``_r``), and her
    engagement's (``_s``, SPEC 17) where the model learns it."""
    core, s = value if engaged else (value, None)
    out = list(zip(("_w", "_r"), core)) if isinstance(core, tuple) else [("" if s is None else "_w", core)]
    return out if s is None else [*out, ("_s", s)]


def train(config: Config, tables: Tables, records: Records, state: TrainState, ckpt_path: str,
          writer=None, progress: bool = True, stop_after: int | None = None, parallel=LOCAL,
          stop_requested=None, iterate=None, task: str = "type") -> TrainState:
    """Run meta iterations ``state.iteration .. train.iterations - 1``.

    Writes a checkpoint every ``train.checkpoint_every`` iterations and at the end; on Ctrl-C
    saves one and raises :class:`Interrupted`; on a non-finite loss or utility keeps the last
    good checkpoint and raises :class:`NonFiniteError`. ``stop_after`` ends early (for tests).

    With several processes (``parallel``, ``torchstack.game.distributed``) every process runs this loop
    on the same batches and only the writing one saves checkpoints, logs and shows the bar;
    ``stop_requested()`` (set by a signal handler) is then polled by all processes together at
    the start of each iteration, so that they all stop after the same iteration.

    ``iterate(params, generator, watch) -> (params, MetaStats)``: one meta iteration with batches of its
    own (``records`` then unused; default: :func:`sample_batch`'s trees and the model's meta iteration);
    ``task``: what a task of ``MetaStats.loss_per_type`` is in the logs (``loss/type_k``, ``loss/person_k``).
    """
    from tqdm import tqdm

    tc = config.train
    model = model_of(config, tables)
    alpha, beta, total = model.steps(tc)
    solver = LeaderSolverOptions.from_config(config.solver)
    every = config.solver.warm_every if iterate is None else 0  # an iterate of its own solves cold
    warm = WarmStarts.from_state(state.warm, every, tables.next_state.device) if every else COLD
    if iterate is None:
        pool = TreeIndex.build(training_pool(config, records))

        def iterate(params, generator, watch):
            _, tr, te = sample_batch(config, pool, generator)
            return model.meta_iteration(params, tr, te, alpha, beta, tc.first_order, watch, solver, parallel=parallel,
                                        warm=warm)
    watched = [(s, state_index(config.scenario, s)) for s in WATCHED if _on_road(config.scenario, s)]
    watch = [w for _, w in watched]
    in_iteration, rng_before = False, None
    writes = parallel.is_writer

    def save():
        if writes:
            save_atomic(state.checkpoint(config, model, parallel.world_size), ckpt_path)

    bar = tqdm(total=total, initial=state.iteration, desc="meta-training", disable=not (progress and writes),
               dynamic_ncols=True, leave=True)
    try:
        while state.iteration < total:
            if stop_after is not None and state.iteration >= stop_after:
                break
            if stop_requested is not None and parallel.any(stop_requested()):
                raise KeyboardInterrupt
            rng_before = state.generator.get_state()  # restored if this iteration is interrupted
            in_iteration = True
            g, stats = iterate(state.params, state.generator, watch)
            it = state.iteration
            if not math.isfinite(stats.loss) or not params_finite(g):
                raise NonFiniteError(f"the {'loss' if not math.isfinite(stats.loss) else 'meta utility'} became "
                                     f"non-finite at iteration {it + 1}")
            warm_state = warm.state_dict() if every else None
            state.params, state.iteration, state.warm, in_iteration = g, it + 1, warm_state, False
            extra = model.describe(g)
            record = {"iteration": it + 1, "loss": stats.loss,
                      **{f"loss_{'_'.join(map(str, s))}": stats.loss_at[w] for s, w in watched},
                      **{f"loss_{task}_{k + 1}": v for k, v in stats.loss_per_type.items()}, **extra}
            state.history.append(record)
            if writer is not None and writes:
                writer.add_scalar("loss/test", stats.loss, it + 1)
                for s, w in watched:
                    if math.isfinite(stats.loss_at[w]):
                        writer.add_scalar(f"loss/state_{s[0]}_{s[1]}_{s[2]}", stats.loss_at[w], it + 1)
                for k, v in stats.loss_per_type.items():
                    writer.add_scalar(f"loss/{task}_{k + 1}", v, it + 1)
                for name, value in (("alpha", alpha), ("beta", beta)):
                    for suffix, v in step_size_names(value, getattr(model, "engaged", False)):
                        writer.add_scalar(f"step_size/{name}{suffix}", v, it + 1)
                for name, v in extra.items():
                    writer.add_scalar(name, v, it + 1)
            bar.update(1)
            bar.set_postfix(loss=f"{stats.loss:.3f}")
            if tc.checkpoint_every and state.iteration % tc.checkpoint_every == 0:
                save()
    except KeyboardInterrupt:
        bar.close()
        if in_iteration:  # the interrupted iteration did not happen: undo its draws
            state.generator.set_state(rng_before)
        save()
        raise Interrupted(f"interrupted after iteration {state.iteration}; checkpoint saved to {ckpt_path}") from None
    finally:
        bar.close()
    save()
    return state
