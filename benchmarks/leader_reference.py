#!/usr/bin/env python3
"""The leader subproblem's reference set (issue 13): instances and their reference maxima.

    python benchmarks/leader_reference.py      # needs scipy; about 6 minutes on 2 cores
    python benchmarks/leader_reference.py --lambdas   # the set at lam = 1, 30, 100, 1000 (issue 20)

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
``tests/data/leader_reference.npz``; ``tests/game/test_game.py`` checks the default solver against it.

``--engagement`` (issue 29) writes ``tests/data/leader_reference_engagement.npz``: 400 instances of the
mixture subproblem of SPEC 17, max_u u^T A (s y(u) + (1 - s) e_keep), 200 ``random`` and 200 ``paper DP``,
each with its own s ~ U(0.02, 0.98); reference = the best of 150-start SLSQP on the mixture objective
itself (``mixture_slsqp_best``) and the heavy run of this package's solver on A' = s A + (1 - s) A[:, keep] 1^T.

``--lambdas`` (issue 20) writes ``tests/data/leader_reference_lambdas.npz``: at each of lam = 1,
30, 100 and 1000, 150 instances, 100 ``normal`` (A = N(0, 1), B = 3 N(0, 1)) and 50 ``paper DP``.
Its reference adds a third method: SLSQP started from each optimum of the Conitzer-Sandholm
linear programs (the strong Stackelberg strategies, one per driver action), moved 1e-3 toward
the simplex's centre; at large lam the leader's maximum sits in a narrow basin next to one of
them that random starts and grids can miss.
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


def pool_map(fn, jobs: list, processes: int, chunksize: int, desc: str) -> np.ndarray:
    """``fn`` over ``jobs`` in ``processes`` worker processes, in order, with a progress bar."""
    from tqdm import tqdm
    with Pool(processes) as pool:
        return np.array(list(tqdm(pool.imap(fn, jobs, chunksize=chunksize), total=len(jobs), desc=desc)))


def save_npz(out: str, **arrays) -> None:
    """The reference set written atomically (a half-written file never stands at ``out``)."""
    tmp = out + ".part.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, out)
    print(f"wrote {out}")


def dp_instances(tables, n, gen):
    """``n`` composite utilities (A, B) of random states of ``tables``, random V at the next states."""
    from torchstack.game.fse import composite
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


LAMBDAS = (1.0, 30.0, 100.0, 1000.0)


def lambda_instances(seed=20):
    """``(A, B [N, 6, 6] float32, family [N] int, lam [N])`` of the reference set of ``--lambdas``."""
    import torchstack
    gen = torch.Generator().manual_seed(seed)
    paper = torchstack.build_tables()
    As, Bs, fam, lams = [], [], [], []
    for lam in LAMBDAS:
        As.append(torch.randn(100, 6, 6, generator=gen))
        Bs.append(3 * torch.randn(100, 6, 6, generator=gen))
        A, B = dp_instances(paper, 50, gen)
        As.append(A)
        Bs.append(B)
        fam += [0] * 100 + [1] * 50
        lams += [lam] * 150
    return torch.cat(As).float(), torch.cat(Bs).float(), np.array(fam), np.array(lams)


def _slsqp_lp(args):
    from slsqp_reference import polish_from_optima, slsqp_best, strong_stackelberg
    i, a, b, lam = args
    _, optima = strong_stackelberg(a, b)
    return (slsqp_best(a, b, lam, starts=150, seed=2000 + i, exact_gradient=True),
            polish_from_optima(a, b, lam, [u for _, u in optima]))


def main_lambdas(out, processes):
    from torchstack.game.solver import LeaderSolverOptions, solve_leader
    A32, B32, fam, lams = lambda_instances()
    A, B = A32.double(), B32.double()
    heavy = np.concatenate([solve_leader(A[lams == lam], B[lams == lam], lam, LeaderSolverOptions(**HEAVY))[0].numpy()
                            for lam in LAMBDAS])
    jobs = [(i, A[i].numpy(), B[i].numpy(), float(lams[i])) for i in range(A.shape[0])]
    both = pool_map(_slsqp_lp, jobs, processes, 4, "SLSQP")
    slsqp, polish = both[:, 0], both[:, 1]
    reference = np.maximum(np.maximum(heavy, slsqp), polish)
    for lam in LAMBDAS:
        m = lams == lam
        print(f"lam {lam:g}: heavy run short of the reference by > 1e-4 on {(heavy[m] < reference[m] - 1e-4).sum()}, "
              f"150-start SLSQP on {(slsqp[m] < reference[m] - 1e-4).sum()}, the LP polish on "
              f"{(polish[m] < reference[m] - 1e-4).sum()} (of {m.sum()})")
    save_npz(out, A=A32.numpy(), B=B32.numpy(), family=fam, families=np.array(["normal", "paper DP"]),
             lam=lams, slsqp=slsqp, polish=polish, heavy=heavy, reference=reference)


def engagement_instances(seed=29):
    """``(A, B [N, 6, 6] float32, family [N] int, s [N] float64)`` of the reference set of ``--engagement``."""
    import torchstack
    gen = torch.Generator().manual_seed(seed)
    A_r, B_r = -10 * torch.rand(200, 6, 6, generator=gen), -10 * torch.rand(200, 6, 6, generator=gen)
    A_p, B_p = dp_instances(torchstack.build_tables(), 200, gen)
    s = 0.02 + 0.96 * torch.rand(400, generator=gen, dtype=torch.float64)
    return (torch.cat([A_r, A_p]).float(), torch.cat([B_r, B_p]).float(), np.array([0] * 200 + [1] * 200), s.numpy())


def _mixture(args):
    from slsqp_reference import mixture_slsqp_best
    i, a, b, s = args
    return mixture_slsqp_best(a, b, LAM, s, starts=150, seed=2900 + i)


def main_engagement(out, processes):
    from torchstack.game.fse import engaged_leader_utility
    from torchstack.game.solver import LeaderSolverOptions, solve_leader
    A32, B32, fam, s = engagement_instances()
    A, B = A32.double(), B32.double()
    heavy, _ = solve_leader(engaged_leader_utility(A, torch.from_numpy(s)[:, None, None]), B, LAM,
                            LeaderSolverOptions(**HEAVY))
    heavy = heavy.numpy()
    jobs = [(i, A[i].numpy(), B[i].numpy(), float(s[i])) for i in range(A.shape[0])]
    slsqp = pool_map(_mixture, jobs, processes, 4, "150-start SLSQP")
    reference = np.maximum(heavy, slsqp)
    print(f"heavy run above SLSQP by > 1e-6 on {(heavy > slsqp + 1e-6).sum()}, below by > 1e-6 on "
          f"{(heavy < slsqp - 1e-6).sum()} (of {len(s)}; most {max(0.0, (slsqp - heavy).max()):.1e})")
    save_npz(out, A=A32.numpy(), B=B32.numpy(), family=fam, families=np.array(["random", "paper DP"]),
             s=s, lam=LAM, slsqp=slsqp, heavy=heavy, reference=reference)


def _slsqp(args):
    from slsqp_reference import slsqp_best
    i, a, b = args
    return slsqp_best(a, b, LAM, starts=150, seed=1000 + i, exact_gradient=True)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=os.path.join(ROOT, "tests", "data", "leader_reference.npz"))
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--lambdas", action="store_true", help="the set at lam = 1, 30, 100, 1000 (issue 20)")
    p.add_argument("--engagement", action="store_true", help="the mixture subproblem of SPEC 17 (issue 29)")
    args = p.parse_args()
    torch.set_default_dtype(torch.float64)
    if args.engagement:
        return main_engagement(os.path.join(ROOT, "tests", "data", "leader_reference_engagement.npz"), args.processes)
    if args.lambdas:
        return main_lambdas(os.path.join(ROOT, "tests", "data", "leader_reference_lambdas.npz"), args.processes)

    from torchstack.game.solver import LeaderSolverOptions, solve_leader
    A32, B32, fam = instances()
    A, B = A32.double(), B32.double()
    t0 = time.time()
    heavy, _ = solve_leader(A, B, LAM, LeaderSolverOptions(**HEAVY))
    print(f"heavy run: {time.time() - t0:.0f} s for {A.shape[0]} instances", flush=True)
    t0 = time.time()
    jobs = [(i, A[i].numpy(), B[i].numpy()) for i in range(A.shape[0])]
    slsqp = pool_map(_slsqp, jobs, args.processes, 8, "150-start SLSQP")
    print(f"SLSQP: {time.time() - t0:.0f} s", flush=True)
    heavy = heavy.numpy()
    reference = np.maximum(heavy, slsqp)
    for i, (name, _) in enumerate(FAMILIES):
        m = fam == i
        print(f"{name:>14}: {m.sum()} instances; heavy run above SLSQP by > 1e-6 on {(heavy[m] > slsqp[m] + 1e-6).sum()}, "
              f"below by > 1e-6 on {(heavy[m] < slsqp[m] - 1e-6).sum()} (most {max(0, (slsqp[m] - heavy[m]).max()):.1e})")
    save_npz(args.out, A=A32.numpy(), B=B32.numpy(), family=fam, families=np.array([f for f, _ in FAMILIES]),
             slsqp=slsqp, heavy=heavy, reference=reference, lam=LAM)


if __name__ == "__main__":
    main()
