#!/usr/bin/env python3
"""The restricted-face reference set of SPEC 19's shield: leader subproblems on a face of the simplex.

    OMP_NUM_THREADS=1 python benchmarks/make_face_reference.py   # about 10 minutes on one core

Writes ``tests/data/leader_reference_faces.npz``: instances max_{u in F} u^T A y(u), F = {u in the simplex :
u_a = 0 for a not allowed}, 6 x 6, in five families:

* ``uniform`` (60 at each of lam = 1, 10, 30): A, B = -10 U(0, 1), a random face of 1 to 5 actions;
* ``normal`` (40 at each lam): A = N(0, 1), B = 3 N(0, 1), a random face;
* ``paper DP`` and ``paper DP swept`` (60 each, lam = 10): the composites g + gamma V(next state) of a random
  state of the paper's scenario (``lane_change`` paper / swept) whose shield restricts the leader
  (``keep_viable``'s mask, the real A_safe), the leader's reward and a random driver type's, V = -10 U(0, 1);
* ``traffic DP`` (60, lam = 10): likewise on configs/traffic.toml at a random episode step and stage, its
  vehicles' utilities and collisions (``alive``) in the composites, the mask of that step.

Each instance's ``slsqp`` is the best of 150 SLSQP solves on the face (``tests/face_reference.py``: the
forbidden coordinates bounded to 0, starts uniform on the face, exact gradient), ``heavy`` a heavy run of the
package's solver on the face (grid 1/13, its 32 best points, up to 64 other local maxima among its 512 best,
300 iterations), ``reference`` the better of the two, and ``lp`` the strong Stackelberg value on the face
(``linprog``), SPEC 18's upper bound where the response is sharp. Instances are stored in float32 (read back
exactly as float64).
"""
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

OUT = os.path.join(ROOT, "tests", "data", "leader_reference_faces.npz")
FAMILIES = ("uniform", "normal", "paper DP", "paper DP swept", "traffic DP")
HEAVY = dict(resolution=13, top_k=32, basins=64, pool=512, iterations=300)


def random_faces(n, gen):
    """``[n, 6]`` bool: faces of 1 to 5 actions (sizes uniform), the actions uniform."""
    size = torch.randint(1, 6, (n,), generator=gen)
    order = torch.rand(n, 6, generator=gen).argsort(-1)
    return torch.zeros(n, 6, dtype=torch.bool).scatter(1, order, torch.arange(6).expand(n, 6) < size[:, None])


def dp_face_instances(tables, mask, n, gen, utilities=None, alive=None):
    """``n`` composites (A, B) at random states where ``mask [S, 6]`` restricts the leader, with random V,
    and their masks. ``utilities``: per-instance ``(g^L, g^F)`` builders (traffic); default the tables'."""
    from torchstack.game.fse import composite
    S = tables.next_state.shape[0]
    restricted = (~mask.all(-1)).nonzero().flatten()
    x = restricted[torch.randint(restricted.numel(), (n,), generator=gen)]
    k = torch.randint(tables.driver_reward.shape[0], (n,), generator=gen)
    As, Bs = [], []
    for i in range(n):
        VL, VF = -10 * torch.rand(S, generator=gen), -10 * torch.rand(S, generator=gen)
        gL, gF = (tables.leader_reward, tables.driver_reward[k[i]]) if utilities is None else utilities(i, int(k[i]))
        live = None if alive is None else alive(i)
        As.append(composite(gL, VL, tables.next_state, tables.config.gamma, live)[x[i]])
        Bs.append(composite(gF, VF, tables.next_state, tables.config.gamma, live)[x[i]])
    return torch.stack(As), torch.stack(Bs), mask[x]


def instances(seed=19):
    import dataclasses

    from torchstack.config import ScenarioConfig, load_config
    from torchstack.game.layouts import Road, driver_coefficients, leader_coefficients
    from torchstack.game.safety import keep_viable
    from torchstack.game.scenario import build_tables
    gen = torch.Generator().manual_seed(seed)
    As, Bs, Fs, fam, lams = [], [], [], [], []
    for lam in (1.0, 10.0, 30.0):
        for name, n in (("uniform", 60), ("normal", 40)):
            if name == "uniform":
                A, B = -10 * torch.rand(n, 6, 6, generator=gen), -10 * torch.rand(n, 6, 6, generator=gen)
            else:
                A, B = torch.randn(n, 6, 6, generator=gen), 3 * torch.randn(n, 6, 6, generator=gen)
            As.append(A), Bs.append(B), Fs.append(random_faces(n, gen))
            fam += [FAMILIES.index(name)] * n
            lams += [lam] * n
    for rule, name in (("paper", "paper DP"), ("swept", "paper DP swept")):
        cfg = dataclasses.replace(ScenarioConfig(), lane_change=rule)
        t = build_tables(cfg)
        A, B, F = dp_face_instances(t, keep_viable(cfg, t.next_state, arrival_goal=t.arrival_goal).at(0), 60, gen)
        As.append(A), Bs.append(B), Fs.append(F)
        fam += [FAMILIES.index(name)] * 60
        lams += [10.0] * 60
    cfg = load_config(os.path.join(ROOT, "configs", "traffic.toml")).scenario
    t = build_tables(cfg)
    road, kv = Road(t), keep_viable(cfg, t.next_state, arrival_goal=t.arrival_goal)
    steps = torch.randint(0, kv.static_step + 1, (60,), generator=gen)
    stages = torch.randint(0, cfg.horizon, (60,), generator=gen)
    picks = []
    for i in range(60):  # one instance at a time: its step's mask at its stage
        k, tau = int(steps[i]), int(stages[i])
        mask = kv.plan(k, cfg.horizon)[tau]

        def utilities(_, typ, k=k, tau=tau):
            return (road.utility(t.leader_reward, leader_coefficients(t), k)[tau],
                    road.utility(t.driver_reward[typ], driver_coefficients(t, typ), k)[tau])
        picks.append(dp_face_instances(t, mask, 1, gen, utilities, lambda _, k=k, tau=tau: road.alive(k)[tau]))
    As.append(torch.cat([p[0] for p in picks])), Bs.append(torch.cat([p[1] for p in picks]))
    Fs.append(torch.cat([p[2] for p in picks]))
    fam += [FAMILIES.index("traffic DP")] * 60
    lams += [10.0] * 60
    return (torch.cat(As).float(), torch.cat(Bs).float(), torch.cat(Fs), np.array(fam), np.array(lams))


def main():
    from face_reference import face_lp_value, face_slsqp_best

    from torchstack.game.solver import LeaderSolverOptions, solve_leader
    torch.set_default_dtype(torch.float64)
    A32, B32, F, fam, lams = instances()
    A, B = A32.double(), B32.double()
    N = A.shape[0]
    heavy = np.empty(N)
    for lam in np.unique(lams):
        m = torch.from_numpy(lams == lam)
        heavy[m.numpy()] = solve_leader(A[m], B[m], float(lam), LeaderSolverOptions(**HEAVY), allowed=F[m])[0].numpy()
    t0 = time.time()
    slsqp, lp = np.empty(N), np.empty(N)
    for i in range(N):
        a, b, f = A[i].numpy(), B[i].numpy(), F[i].numpy()
        slsqp[i] = face_slsqp_best(a, b, float(lams[i]), f, starts=150, seed=1900 + i)
        lp[i] = face_lp_value(a, b, f)
        if i % 50 == 0:
            print(f"{i}/{N} {time.time() - t0:.0f} s", flush=True)
    reference = np.maximum(heavy, slsqp)
    print(f"heavy run above SLSQP by > 1e-6 on {(heavy > slsqp + 1e-6).sum()}, below by > 1e-6 on "
          f"{(heavy < slsqp - 1e-6).sum()} (of {N}; most {max(0.0, (slsqp - heavy).max()):.1e})")
    tmp = OUT + ".part.npz"
    np.savez_compressed(tmp, A=A32.numpy(), B=B32.numpy(), allowed=F.numpy(), family=fam,
                        families=np.array(FAMILIES), lam=lams, slsqp=slsqp, heavy=heavy, reference=reference, lp=lp)
    os.replace(tmp, OUT)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
