"""Driver data: decision trees of driver responses (SPEC.md section 5, paper Sec. 4.3.1).

A decision tree starts at a uniformly drawn state x0, draws a random leader policy
u_{t,x} (uniform(0,1) entries normalized per (t, x)), computes the driver's best response
to it with her true utility, and records her pure action at every state the tree reaches:
X_0 = {x0}, X_{t+1} = the distinct f(x, a, b_{t,x}) over x in X_t and every action a of the leader.

Records are kept as flat tensors (one row per (tree, t, x)); :func:`pack_stage` turns the
rows of several tasks at one stage t into padded, weighted batches for the losses.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from ..game.fse import driver_best_response
from ..game.layouts import Road
from ..game.scenario import Tables


@dataclass(frozen=True)
class Records:
    """Observed (t, x, u_{t,x}, b_{t,x}) rows. N rows; all tensors share the first dimension."""

    driver_type: torch.Tensor
    """``[N]`` int64, 0-based type index (type 1 is 0)."""
    tree: torch.Tensor
    """``[N]`` int64, tree index within its type."""
    t: torch.Tensor
    """``[N]`` int64 stage."""
    state: torch.Tensor
    """``[N]`` int64 flat state x."""
    leader: torch.Tensor
    """``[N, mL]`` the announced leader strategy u_{t,x}."""
    action: torch.Tensor
    """``[N]`` int64 the driver's recorded pure action b_{t,x} (keep where sigma(t) = 0)."""
    layout: torch.Tensor | None = None
    """``[N]`` int64 the road the tree was drawn on (an index into the run's roads,
    :func:`torchstack.game.layouts.training_roads`; 0: the scenario's own). Zeros when not given."""
    step: torch.Tensor | None = None
    """``[N]`` int64 the episode step the tree starts at (its stage t sees the vehicles of step + t). Zeros when not
    given."""

    def __post_init__(self):
        for name in ("layout", "step"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, torch.zeros_like(self.tree))

    def __len__(self) -> int:
        return self.tree.shape[0]

    def select(self, mask: torch.Tensor) -> "Records":
        return Records(*(getattr(self, f)[mask] for f in _FIELDS))

    def of_type(self, driver_type: int) -> "Records":
        """The rows of one driver type (0-based)."""
        return self.select(self.driver_type == driver_type)

    def of_trees(self, driver_type: int, trees: torch.Tensor) -> "Records":
        """The rows of the given trees of one type."""
        return self.select((self.driver_type == driver_type) & torch.isin(self.tree, trees))

    def to(self, device) -> "Records":
        return Records(*(getattr(self, f).to(device) for f in _FIELDS))

    def to_dict(self) -> dict:
        return {f: getattr(self, f) for f in _FIELDS}

    @staticmethod
    def cat(parts) -> "Records":
        return Records(*(torch.cat([getattr(p, f) for p in parts]) for f in _FIELDS))


_STEPS = 2 ** 20
"""Start steps per layout in a :class:`TreeIndex` site number."""

_FIELDS = ("driver_type", "tree", "t", "state", "leader", "action", "layout", "step")


@dataclass(frozen=True)
class TreeIndex:
    """Where the rows of each (type, tree) of a :class:`Records` lie, so that whole trees are
    selected by slicing instead of a scan of every row (the sampling of Alg. 1, every iteration)."""

    records: Records
    order: torch.Tensor
    """``[N]`` row numbers sorted by (type, tree); rows of one tree keep their order."""
    start: torch.Tensor
    """``[types, trees]`` first position in ``order`` of each tree's rows."""
    count: torch.Tensor
    """``[types, trees]`` rows of each tree."""
    site: torch.Tensor = None
    """``[types, trees]`` where each tree was drawn: its (``layout``, ``step``) as one number (:meth:`sites`)."""

    @staticmethod
    def build(records: Records) -> "TreeIndex":
        n_trees = int(records.tree.max()) + 1 if len(records) else 1
        n_types = int(records.driver_type.max()) + 1 if len(records) else 1
        key = records.driver_type * n_trees + records.tree
        order = torch.argsort(key, stable=True)
        count = torch.bincount(key, minlength=n_types * n_trees).view(n_types, n_trees)
        start = (torch.cumsum(count.flatten(), 0) - count.flatten()).view(n_types, n_trees)
        site = torch.full((n_types * n_trees,), -1, dtype=torch.long)
        site[key.cpu()] = (records.layout * _STEPS + records.step).cpu()  # every row of a tree says the same
        return TreeIndex(records, order, start, count, site.view(n_types, n_trees))

    def sites(self, driver_type: int) -> list:
        """The distinct places (layout * 2**20 + step) where trees of one type were drawn."""
        return torch.unique(self.site[driver_type][self.site[driver_type] >= 0]).tolist()

    def trees_at(self, driver_type: int, site: int) -> torch.Tensor:
        """``[n]`` the trees of one type drawn at one place (:meth:`sites`)."""
        return (self.site[driver_type] == site).nonzero().flatten()

    def of_trees(self, driver_type: int, trees: torch.Tensor) -> Records:
        """The rows of the given (distinct) trees of one type, in the order of
        :meth:`Records.of_trees`."""
        trees = trees.to(self.start.device)
        first, n = self.start[driver_type, trees], self.count[driver_type, trees]
        offset = torch.arange(int(n.sum()), device=n.device) - torch.repeat_interleave(torch.cumsum(n, 0) - n, n)
        rows = self.order[torch.repeat_interleave(first, n) + offset]
        return self.records.select(torch.sort(rows).values)


def random_leader_policies(n: int, T: int, S: int, mL: int, generator: torch.Generator,
                           dtype=torch.float64) -> torch.Tensor:
    """``[n, T, S, mL]`` independent uniform(0,1) entries, normalized per (t, x) (SPEC 5)."""
    u = torch.rand(n, T, S, mL, generator=generator, dtype=dtype)
    return u / u.sum(-1, keepdim=True)


def generate_trees(tables: Tables, type_index: int, n_trees: int, generator: torch.Generator,
                   driver_action: str = "argmax", chunk: int = 256, road: Road | None = None, step: int = 0) -> Records:
    """Decision trees of one driver type (SPEC 5). ``type_index`` is 0-based (type 1 is 0).

    ``road`` (optional, a :class:`~torchstack.game.layouts.Road` of ``tables``): with traffic, the trees
    start at episode ``step``; she answers with her per-stage utilities among the vehicles, and a move
    that meets one ends the tree's branch (SPEC 14). Trees are made ``chunk`` at a time, so memory stays
    bounded (``[chunk, T, S, mL]``)."""
    if n_trees > chunk:
        parts, done = [], 0
        while done < n_trees:
            part = generate_trees(tables, type_index, min(chunk, n_trees - done), generator, driver_action, chunk,
                                  road, step)
            parts.append(dataclasses.replace(part, tree=part.tree + done))
            done += min(chunk, n_trees - done)
        return Records.cat(parts)
    cfg = tables.config
    ns = tables.next_state
    S, mL, mF = ns.shape
    T = cfg.horizon
    x0 = torch.randint(S, (n_trees,), generator=generator)
    u = random_leader_policies(n_trees, T, S, mL, generator)
    arrival = tables.arrival_goal
    her = tables.driver_reward[type_index] if road is None else road.her_utility(type_index, step)
    alive = None if road is None else road.alive(step)
    _, y = driver_best_response(ns, her, tables.terminal_reward, u, cfg.driver_sigma(type_index), cfg.lam, cfg.gamma,
                                arrival, alive=alive)  # y [n, T, S, mF]; keep where her own sigma is 0 (SPEC 17)
    if driver_action == "argmax":
        b = y.argmax(-1)
    elif driver_action == "sample":
        b = torch.multinomial(y.reshape(-1, mF), 1, generator=generator).view(n_trees, T, S)
    else:
        raise ValueError(f"driver_action: expected 'argmax' or 'sample', got {driver_action!r}")
    member = torch.zeros(n_trees, S, dtype=torch.bool)
    member[torch.arange(n_trees), x0] = True
    rows = []
    for t in range(T):
        tree_idx, x = member.nonzero(as_tuple=True)  # sorted by tree, then state
        rows.append((tree_idx, torch.full_like(x, t), x, u[tree_idx, t, x], b[tree_idx, t, x]))
        if t + 1 < T:
            # every leader action a with u > 0 (all of them: uniform entries are positive)
            bt = b[tree_idx, t, x]
            nxt = ns[x, :, bt]  # [rows, mL]
            goes_on = torch.ones(()) if alive is None else alive[t][x, :, bt].to(torch.get_default_dtype())
            reached = torch.zeros(n_trees, S)
            reached.index_put_((tree_idx.unsqueeze(1).expand_as(nxt), nxt), goes_on.expand(nxt.shape), accumulate=True)
            member = reached > 0
    tree, tt, state, leader, action = (torch.cat(c) for c in zip(*rows))
    return Records(torch.full_like(tree, type_index), tree, tt, state, leader, action, step=torch.full_like(tree, step))


def generate_dataset(tables: Tables, trees_per_type: int, seed: int, driver_action: str = "argmax",
                     roads: tuple | None = None, start_steps: int = 1) -> Records:
    """Decision trees for every driver type from one seeded generator (types in order 1..N).

    ``roads`` (:func:`torchstack.game.layouts.training_roads`) and ``start_steps``: each tree is drawn on
    a road (among its vehicles, if it has any) and at a start step drawn uniformly (SPEC 14, "Layouts"); its
    rows say which (``layout``, ``step``). Without ``roads``, on ``tables``' own road without its vehicles
    at step 0 (the paper's data, exactly)."""
    g = torch.Generator().manual_seed(seed)
    if roads is None:
        return Records.cat([generate_trees(tables, k, trees_per_type, g, driver_action)
                            for k in range(tables.config.num_types)])
    parts = []
    for k in range(tables.config.num_types):
        where = torch.randint(len(roads), (trees_per_type,), generator=g)
        when = torch.randint(start_steps, (trees_per_type,), generator=g)
        for c in torch.unique(where * start_steps + when).tolist():
            ids = ((where * start_steps + when) == c).nonzero().flatten()  # the trees drawn there keep their numbers
            lay, st = divmod(c, start_steps)
            part = generate_trees(roads[lay].tables, k, ids.numel(), g, driver_action, road=roads[lay], step=st)
            parts.append(dataclasses.replace(part, tree=ids[part.tree], layout=torch.full_like(part.tree, lay)))
    return Records.cat(parts)


@dataclass(frozen=True)
class StageBatch:
    """Padded observations of J tasks at nx states of one stage.

    ``leader [J, nx, N, mL]``, ``action [J, nx, N, mF]`` (one-hot), ``weight [J, nx, N]``: 1/N_{j,x}
    on real rows, 0 on padding, so the weighted sum is the per-(task, state) mean of eq. (9);
    ``count [J, nx]`` rows per (task, state).
    """

    states: torch.Tensor
    leader: torch.Tensor
    action: torch.Tensor
    weight: torch.Tensor
    count: torch.Tensor

    def of_states(self, lo: int, hi: int) -> "StageBatch":
        """The states lo..hi-1 of the batch (views; the row padding N stays the same)."""
        return StageBatch(self.states[lo:hi], self.leader[:, lo:hi], self.action[:, lo:hi], self.weight[:, lo:hi],
                          self.count[:, lo:hi])


def pack_stage(tasks: list[Records], t: int, states: torch.Tensor, mF: int) -> StageBatch:
    """Rows of each task at stage ``t`` grouped by state, for the ``states`` given (sorted)."""
    J, nx = len(tasks), states.shape[0]
    mL = tasks[0].leader.shape[1]
    dev = states.device
    parts = []
    for j, rec in enumerate(tasks):
        keep = (rec.t == t) & torch.isin(rec.state, states)
        parts.append((torch.full((int(keep.sum()),), j, device=dev), rec.state[keep], rec.leader[keep],
                      rec.action[keep]))
    job, st, lead, act = (torch.cat(c) for c in zip(*parts))
    key = job * nx + torch.searchsorted(states, st)
    order = torch.argsort(key, stable=True)
    key, lead, act = key[order], lead[order], act[order]
    count = torch.bincount(key, minlength=J * nx)
    start = torch.cumsum(count, 0) - count
    rank = torch.arange(key.shape[0], device=dev) - start[key]
    N = max(int(count.max()) if count.numel() else 0, 1)
    dtype = tasks[0].leader.dtype
    leader = torch.zeros(J * nx, N, mL, dtype=dtype, device=dev)
    action = torch.zeros(J * nx, N, mF, dtype=dtype, device=dev)
    weight = torch.zeros(J * nx, N, dtype=dtype, device=dev)
    leader[key, rank] = lead
    action[key, rank, act] = 1.0
    weight[key, rank] = 1.0 / count[key].to(dtype)
    return StageBatch(states, leader.view(J, nx, N, mL), action.view(J, nx, N, mF),
                      weight.view(J, nx, N), count.view(J, nx))


def stage_states(tasks: list[Records], t: int) -> torch.Tensor:
    """Sorted distinct states with at least one row at stage ``t`` in any task."""
    return torch.unique(torch.cat([r.state[r.t == t] for r in tasks]))
