"""Meta-learning from drives against meta-learning from trees, on the same number of decisions (SPEC 16,
issue 28 item 3b; docs/results.md, "Meta-learning from drives (SPEC 16)"). Not run in CI.

Simulated people (``--people`` per type of the scenario, each a twin of her type answering argmax) drive
``--drives`` drives each from seeded random starts (off the obstacles) with the online assistant (SPEC 12) of
an uninformed meta model (the seeded initial parameters: no trees anywhere on the drives' side); each
person's drives are recorded through the recording code (one file per person). Then:

* ``train.py --drives DIR`` meta-trains from them (one task per person);
* ``train.py`` meta-trains from trees, with ``train.trees_per_type`` chosen so that each type's training
  pool holds as many decisions (rows at the sigma = 1 stages) as her people's drives (on average over types);
* ``evaluate.py --starts all --schemes adapted`` adapts each meta model to each type on her trees (the same
  trees for both: the two checkpoints have the same config) and drives her from every start.

(each as the command does it, in this process: :func:`torchstack.runs.run_drives`,
:func:`torchstack.runs.train_checkpoint`, :func:`torchstack.evaluation.evaluate_checkpoint`)

Prints per type the coefficient error ||w_eff - w_eff,true|| of the meta and adapted models and the adapted
model's success rate, for both. ``python experiments/drives_vs_trees.py --out experiments/out/drives_vs_trees``
"""
import argparse
import contextlib
import io
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's package, as the commands it ran before (PYTHONPATH=ROOT)


def record(out: Path, people: int, drives: int, max_steps: int | None, first: int, seed: int) -> dict:
    """The simulated people's recordings in ``out``; returns the rows (her decisions) per type (0-based)."""
    from torchstack.checkpoint import save_recording
    from torchstack.config import Config
    from torchstack.drive.pilot.person import params_digest, twin_recording
    from torchstack.drive.pilot.session import online_assistant
    from torchstack.drive.planning.starts import start_states
    from torchstack.game.scenario import build_tables, state_of
    from torchstack.learn.models import model_of
    config = Config()
    tables = build_tables(config.scenario)
    model = model_of(config, tables)
    params = model.initial(config.train, torch.Generator().manual_seed(seed))
    starts = [s for s in start_states(tables) if state_of(config.scenario, s)[0] < first]
    gen = torch.Generator().manual_seed(seed + 1)
    from tqdm import tqdm
    rows = {}
    out.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=config.scenario.num_types * people, desc="recording people", unit="person")
    for k in range(config.scenario.num_types):
        for i in range(people):
            a = online_assistant(config, {"model": model.kind, "params": params}, tables, model=model)
            rec = twin_recording(a, k, starts, drives, gen, max_steps, "initial", params_digest(model.kind, params))
            save_recording(out / f"type{k + 1}_person{i + 1}.drives.pt", rec)
            rows[k] = rows.get(k, 0) + len(rec)
            bar.update()
    bar.close()
    return rows


def decisions_per_tree(seed: int) -> float:
    """Rows at the sigma = 1 stages per decision tree of the default scenario (what a tree task learns from)."""
    from torchstack.config import Config
    from torchstack.game.scenario import build_tables
    from torchstack.learn.data import generate_dataset
    config = Config()
    tables = build_tables(config.scenario)
    r = generate_dataset(tables, 20, seed, config.train.driver_action)
    decide = torch.tensor(config.scenario.sigma, dtype=torch.bool)[r.t]
    return float(decide.sum()) / (20 * config.scenario.num_types)


def train(config, ckpt: Path, out: Path, drives: Path | None = None) -> None:
    """``train.py`` (with ``--drives DIR``: from the recordings in ``drives``) into ``ckpt``, its logs in OUT/runs and
    its trees in OUT/data; what it prints is dropped."""
    from torchstack.runs import RunOptions, run_drives, train_checkpoint
    if drives is None:
        status = train_checkpoint(config, str(ckpt), logdir=str(out / "runs"), data_dir=str(out / "data"))
    else:
        with contextlib.redirect_stdout(io.StringIO()):  # run_drives reports what it read and learned
            status = run_drives(RunOptions(str(ckpt), str(out / "runs"), str(out / "data"), no_progress=True,
                                           drives=str(drives)), config, "cpu")
    if status:
        sys.exit(f"drives_vs_trees: training {ckpt} failed (exit status {status})")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--people", type=int, default=2, help="simulated people per type (default 2)")
    p.add_argument("--drives", type=int, default=10, help="drives per person (default 10)")
    p.add_argument("--max-steps", type=int, help="step limit of each drive (default: the plan's, plan.max_steps)")
    p.add_argument("--first", type=int, default=4, help="drives start on the road's first FIRST positions (default 4)")
    p.add_argument("--seed", type=int, default=768432)
    p.add_argument("--out", default="experiments/out/drives_vs_trees")
    args = p.parse_args()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    out = Path(args.out).resolve()
    t0 = time.time()
    rows = record(out / "drives", args.people, args.drives, args.max_steps, args.first, args.seed)
    t_rec = time.time() - t0
    from torchstack.config import Config
    held = Config().adapt.held_out_trees
    per_tree = decisions_per_tree(args.seed)
    # adaptation samples adapt.trees of her training pool: the pool holds at least that many trees
    pool = max(round(sum(rows.values()) / len(rows) / per_tree), Config().adapt.trees)
    trees = held + pool
    train_trees = min(Config().train.train_trees, round(pool * 2 / 3))  # SPEC 6's 10 : 5 where the pool is
    test_trees = min(Config().train.test_trees, pool - train_trees)     # smaller than 15 trees
    print(f"recorded {sum(rows.values())} rows in {t_rec:.0f} s; per type {dict((k + 1, n) for k, n in rows.items())}; "
          f"{per_tree:.1f} decisions per tree -> {pool} trees per type ({pool * per_tree:.0f} decisions), "
          f"train.trees_per_type = {trees}, train_trees {train_trees}, test_trees {test_trees}")
    from torchstack.evaluation import evaluate_checkpoint
    from torchstack.runs import run_config
    config = run_config(None, [f"train.trees_per_type={trees}", f"train.train_trees={train_trees}",
                               f"train.test_trees={test_trees}"], seed=args.seed)
    results = {}
    for name, drives in (("drives", out / "drives"), ("trees", None)):
        t = time.time()
        train(config, out / f"{name}.pt", out, drives)
        t_train = time.time() - t
        evaluate_checkpoint(str(out / f"{name}.pt"), schemes=["adapted"], starts="all", out=str(out / f"eval_{name}"),
                            data_dir=str(out / "data"))
        results[name] = json.loads((out / f"eval_{name}" / "results.json").read_text())
        print(f"{name}: train {t_train:.0f} s, evaluate {time.time() - t - t_train:.0f} s")
    report(results)
    print(f"total {time.time() - t0:.0f} s")


def report(results: dict) -> None:
    from torchstack.config import Config
    from torchstack.game.scenario import build_tables
    from torchstack.learn.features import effective_coefficients, true_coefficients
    true = true_coefficients(build_tables(Config().scenario))
    print("| type | coef. error meta (drives / trees) | adapted (drives / trees) | success adapted (drives / trees) |")
    print("| --- | --- | --- | --- |")
    for k in range(true.shape[0]):
        err = {n: {s: float((effective_coefficients(torch.tensor(r["coefficients"][str(k + 1)][s]))
                             - effective_coefficients(true[k])).norm()) for s in ("meta", "adapted")}
               for n, r in results.items()}
        ok = {n: next(s["success_rate"] for s in r["summary"] if s["type"] == k + 1) for n, r in results.items()}
        print(f"| {k + 1} | {err['drives']['meta']:.2f} / {err['trees']['meta']:.2f} | "
              f"{err['drives']['adapted']:.2f} / {err['trees']['adapted']:.2f} | "
              f"{100 * ok['drives']:.0f} % / {100 * ok['trees']:.0f} % |")


if __name__ == "__main__":
    main()
