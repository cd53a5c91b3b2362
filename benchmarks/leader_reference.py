#!/usr/bin/env python3
"""The leader subproblem's reference set (issue 13): instances and their reference maxima.

    python benchmarks/leader_reference.py      # needs scipy; about 6 minutes on 2 cores

3,200 instances of max_u u^T A y(u), y = softmax(10 B^T u), 6 x 6, from four families:
* ``random`` (1,000): A, B = -10 U(0, 1);
* ``sharp`` (800): A = -10 U(0, 1), B = -30 U(0, 1) (three times sharper);
* ``paper DP`` (700) and ``four lanes DP`` (700): the composite utilities of a random state of
  the paper's scenario and of configs/four_lanes.toml, g + gamma V(next state), with the leader's
  reward and a random driver type's, and V = -U(0, 10) (leader) and -U(0, 10) (driver) at
  every state, drawn afresh for each instance.
The instances are stored in float32 (that is the instance: it is read back exactly as float64).
Each reference value is the best of two independent methods: the best of 150 random-start
SLSQP solves (the paper's method, given the exact gradient; ``tests/slsqp_reference.py``) and a heavy run of this
package's solver (grid 1/13, its 32 best points and up to 64 other local maxima among its 512 best,
300 iterations), which shares no start points with SLSQP. Written to
``tests/data/leader_reference.npz``; ``tests/test_game.py`` checks the default solver against it.
"""
import argparse
import os
import sys
import time
from multiprocessing import Pool

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

FAMILIES = (("random", 1000), ("sharp", 800), ("paper DP", 700), ("four lanes DP", 700))
HEAVY = dict(resolution=13, top_k=32, basins=64, pool=512, iterations=300)
LAM = 10.0


def dp_instances(tables, n, gen):
    """``n`` composite utilities (A, B) of random states of ``tables``, random V at the next states."""
    from torchstack.game import composite
    S = tables.next_state.shape[0]
    K = tables.driver_reward.shape[0]
    gamma = tables.config.gamma
    x = torch.randint(S, (n,), generator=gen)
    k = torch.randint(K, (n,), generator=gen)
    VL = -10 * torch.rand(n, S, generator=gen)
    VF = -10 * torch.rand(n, S, generator=gen)
    A = torch.stack([composite(tables.leader_reward, VL[i], tables.next_state, gamma)[x[i]] for i in range(n)])
    B = torch.stack([composite(tables.driver_reward[k[i]], VF[i], tables.next_state, gamma)[x[i]] for i in range(n)])
    return A, B


def instances(seed=13):
    """``(A, B [N, 6, 6] float32, family [N] int)`` of the reference set."""
    import torchstack
    from torchstack.config import load_config
    gen = torch.Generator().manual_seed(seed)
    paper = torchstack.build_tables()
    four = torchstack.build_tables(load_config(os.path.join(ROOT, "configs", "four_lanes.toml")).scenario)
    As, Bs, fam = [], [], []
    for i, (name, n) in enumerate(FAMILIES):
        if name in ("random", "sharp"):
            A = -10 * torch.rand(n, 6, 6, generator=gen)
            B = (-10 if name == "random" else -30) * torch.rand(n, 6, 6, generator=gen)
        else:
            A, B = dp_instances(paper if name == "paper DP" else four, n, gen)
        As.append(A)
        Bs.append(B)
        fam += [i] * n
    return torch.cat(As).float(), torch.cat(Bs).float(), np.array(fam)


def _slsqp(args):
    from slsqp_reference import slsqp_best
    i, a, b = args
    return slsqp_best(a, b, LAM, starts=150, seed=1000 + i, exact_gradient=True)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=os.path.join(ROOT, "tests", "data", "leader_reference.npz"))
    p.add_argument("--processes", type=int, default=2)
    args = p.parse_args()
    torch.set_default_dtype(torch.float64)
    from tqdm import tqdm

    from torchstack.game import LeaderSolverOptions, solve_leader
    A32, B32, fam = instances()
    A, B = A32.double(), B32.double()
    t0 = time.time()
    heavy, _ = solve_leader(A, B, LAM, LeaderSolverOptions(**HEAVY))
    print(f"heavy run: {time.time() - t0:.0f} s for {A.shape[0]} instances", flush=True)
    t0 = time.time()
    jobs = [(i, A[i].numpy(), B[i].numpy()) for i in range(A.shape[0])]
    with Pool(args.processes) as pool:
        slsqp = np.array(list(tqdm(pool.imap(_slsqp, jobs, chunksize=8), total=len(jobs), desc="150-start SLSQP")))
    print(f"SLSQP: {time.time() - t0:.0f} s", flush=True)
    heavy = heavy.numpy()
    reference = np.maximum(heavy, slsqp)
    for i, (name, _) in enumerate(FAMILIES):
        m = fam == i
        print(f"{name:>14}: {m.sum()} instances; heavy run above SLSQP by > 1e-6 on {(heavy[m] > slsqp[m] + 1e-6).sum()}, "
              f"below by > 1e-6 on {(heavy[m] < slsqp[m] - 1e-6).sum()} (most {max(0, (slsqp[m] - heavy[m]).max()):.1e})")
    tmp = args.out + ".part.npz"
    np.savez_compressed(tmp, A=A32.numpy(), B=B32.numpy(), family=fam, families=np.array([f for f, _ in FAMILIES]),
                        slsqp=slsqp, heavy=heavy, reference=reference, lam=LAM)
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
