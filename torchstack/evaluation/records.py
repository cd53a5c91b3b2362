"""What an evaluation records: one :class:`DriveRecord` a drive, and the summaries over them (with SPEC 19's: whether
her start was keep-viable, and how many announcements counted on her answer: put mass on an action after which
her keep crashes or leaves the keep-viable set).

A record carries the drive itself (its start, states and both players' actions, her accumulated reward,
whether it reached the goal or crashed, the forced actions and their notes) and what its world and its
scheme add (``extra``: the world's mismatch with the game's prediction, its refusals and its seconds where the
world is not the game itself, and ``min_ttc`` where it measures the time to collision (SUMO); an online scheme's
announcements, coefficients and lambda-hat; a drive's index and its regret against the oracle from the same
start). :func:`summary` gives per (type, scheme) the counts, means and the mean regret; :func:`with_mismatch` the
abstraction's mismatch by cause; :func:`drive_regrets` each drive's regret and coefficient error;
:func:`sweep_summary` the robustness sweep's recovered fraction.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..game.scenario import action_name, state_of

SHORT_TTC = 1.5
"""A minimum time to collision below this many seconds is a near miss (SPEC 21's target: at least 1.5 s on 99 % of
drives); :func:`with_mismatch` counts the drives under it."""


@dataclass
class DriveRecord:
    """One drive of driver ``type`` (1..N) under ``scheme`` from ``start`` [p, y, v] (``episode``: its index
    among a case's sampled drives)."""

    type: int
    start: list
    scheme: str
    episode: int
    reached: bool
    crashed: bool
    steps: int
    reward: float
    states: list
    leader_actions: list
    driver_actions: list
    forced_applied: bool
    notes: list
    extra: dict = field(default_factory=dict)
    """What its world and scheme add (module docstring), as they name it in results.json."""

    @classmethod
    def of(cls, scenario, k: int, scheme: str, start: int, ep, episode: int = 0, exact: bool = True) -> "DriveRecord":
        """The record of episode ``ep`` of 0-based type ``k`` from flat ``start``; a world that is not the game
        itself (``exact`` False) adds its mismatch per step, the manoeuvres it refused and the drive's seconds, and
        where it measures one, ``min_ttc``: the drive's smallest time to collision in seconds (None: never on a
        collision course)."""
        rec = cls(k + 1, list(state_of(scenario, start)), scheme, episode, ep.reached, ep.crashed, ep.steps,
                  round(ep.total_reward, 6), [list(state_of(scenario, s)) for s in ep.states],
                  [action_name(a) for a in ep.leader_actions], [action_name(b) for b in ep.driver_actions],
                  ep.forced_applied, ep.notes)
        rec.extra.update(viable=ep.viable, keep_unsafe=sum(ep.keep_unsafe))
        if not exact:
            rec.extra.update(mismatch=ep.mismatch, refused=ep.refused, seconds=round(ep.seconds, 3))
            if ep.min_ttc is not None:
                rec.extra["min_ttc"] = None if ep.min_ttc == float("inf") else round(ep.min_ttc, 3)
        return rec

    def to_dict(self) -> dict:
        out = {"type": self.type, "start": self.start, "scheme": self.scheme, "episode": self.episode,
               "reached": self.reached, "crashed": self.crashed, "steps": self.steps, "reward": self.reward,
               "states": self.states, "leader_actions": self.leader_actions, "driver_actions": self.driver_actions,
               "forced_applied": self.forced_applied, "notes": self.notes}
        return {**out, **self.extra}

    def get(self, key: str, default=None):
        """A field or an extra by its results.json name."""
        return self.to_dict().get(key, default)


def summary(records: list) -> list:
    """Per (type, scheme): episodes, successes, crashes, mean steps and reward, and where the oracle ran from
    the same starts, the mean regret (the oracle's accumulated reward minus this scheme's)."""
    rows = [r.to_dict() if isinstance(r, DriveRecord) else r for r in records]
    oracle = {(e["type"], tuple(e["start"]), e["episode"], e.get("drive")): e["reward"] for e in rows
              if e["scheme"] == "oracle"}
    out = {}
    for e in rows:
        key = f"type {e['type']} / {e['scheme']}"
        s = out.setdefault(key, {"type": e["type"], "scheme": e["scheme"], "episodes": 0, "reached": 0,
                                 "crashed": 0, "steps": 0.0, "reward": 0.0, "viable": 0, "crashed_viable": 0,
                                 "keep_unsafe": 0})
        s["episodes"] += 1
        s["reached"] += int(e["reached"])
        s["crashed"] += int(e.get("crashed", False))
        s["viable"] += int(bool(e.get("viable")))
        s["crashed_viable"] += int(bool(e.get("viable")) and e.get("crashed", False))
        s["keep_unsafe"] += e.get("keep_unsafe", 0)
        s["steps"] += e["steps"]
        s["reward"] += e["reward"]
        ref = oracle.get((e["type"], tuple(e["start"]), e["episode"], e.get("drive")))
        if ref is not None:
            s.setdefault("regret", 0.0)
            s["regret"] += ref - e["reward"]
    for s in out.values():
        s["success_rate"] = s["reached"] / s["episodes"]
        s["mean_steps"] = s.pop("steps") / s["episodes"]
        s["mean_reward"] = s.pop("reward") / s["episodes"]
        s["mean_regret"] = s.pop("regret") / s["episodes"] if "regret" in s else None
    return list(out.values())


def with_mismatch(rows: list, records: list) -> list:
    """The summary's ``rows`` with the abstraction's mismatch in a simulator (SPEC 15): the share of steps whose
    next state or crash differs from the game's prediction, by cause, the manoeuvres the world refused (SUMO: a lane
    change without a gap) and the mean seconds of a drive; where the world measures the time to collision, the
    smallest of the drives' (``min_ttc``, None: none was on a collision course) and how many drives came under
    :data:`SHORT_TTC` (``short_ttc``)."""
    for s in rows:
        eps = [e.to_dict() for e in records if e.type == s["type"] and e.scheme == s["scheme"]]
        steps = [m for e in eps for m in e["mismatch"]]
        causes = {}
        for m in steps:
            for c in m:
                causes[c] = causes.get(c, 0) + 1
        s["steps_total"], s["mismatched_steps"] = len(steps), sum(bool(m) for m in steps)
        s["mismatch_by_cause"] = causes
        s["refused"] = sum(e.get("refused", 0) for e in eps)
        s["mean_seconds"] = sum(e["seconds"] for e in eps) / max(len(eps), 1)
        ttc = [e["min_ttc"] for e in eps if "min_ttc" in e]
        if ttc:
            seen = [t for t in ttc if t is not None]
            s["min_ttc"] = min(seen) if seen else None
            s["short_ttc"] = sum(t < SHORT_TTC for t in seen)
    return rows


def drive_regrets(records: list, tables, logdir: str | None = None) -> None:
    """Each drive's regret against the oracle's drive from the same start (same type, same drive), and for the
    online scheme its coefficient error (effective coefficients, where she has any), in the records' extras;
    logged to TensorBoard under ``logdir`` (if given)."""
    from ..game.scenario import COEFFICIENTS
    from ..learn.features import effective_coefficients, true_coefficients
    oracle = {(e.type, e.extra["drive"]): e.reward for e in records if e.scheme == "oracle"}
    true = effective_coefficients(true_coefficients(tables).cpu())
    for e in records:
        e.extra["regret"] = round(oracle[(e.type, e.extra["drive"])] - e.reward, 6)
        c = e.extra.get("coefficients")
        if c is not None and not bool(true[e.type - 1].isnan().any()):
            err = effective_coefficients(torch.tensor(c)) - true[e.type - 1]
            e.extra["coefficient_error"] = round(float(err.norm()), 6)
    if logdir:
        from torch.utils.tensorboard import SummaryWriter
        with SummaryWriter(logdir) as writer:
            for e in records:
                x = e.extra
                writer.add_scalar(f"type{e.type}/{e.scheme}/regret", x["regret"], x["drive"])
                if x.get("coefficients") is not None:
                    for name, v in zip(COEFFICIENTS, x["coefficients"]):
                        writer.add_scalar(f"type{e.type}/online/coefficients/{name}", v, x["drive"])
                    if "coefficient_error" in x:
                        writer.add_scalar(f"type{e.type}/online/coefficient_error", x["coefficient_error"], x["drive"])


def sweep_summary(sweeps: list) -> list:
    """Per swept drive: its deviations, how many still reach the goal, the fraction and the mean delay."""
    out = []
    for sw in sweeps:
        n = len(sw["cases"])
        rec = sum(c["reached"] for c in sw["cases"])
        delays = [c["delay"] for c in sw["cases"] if c["delay"] is not None]
        out.append({**{k: v for k, v in sw.items() if k != "cases"}, "deviations": n, "recovered": rec,
                    "recovered_fraction": rec / n if n else None,
                    "mean_delay": sum(delays) / len(delays) if delays else None, "cases": sw["cases"]})
    return out


def by_scheme_and_drive(records: list, key: str) -> dict:
    """scheme -> ``[types, drives]`` of ``key`` per record (drive mode), for tables and figures."""
    out = {}
    for e in records:
        d = e.to_dict() if isinstance(e, DriveRecord) else e
        if key in d:
            out.setdefault(d["scheme"], {}).setdefault(d["type"], {})[d["drive"]] = d[key]
    return {s: [[v[d] for d in sorted(v)] for _, v in sorted(per.items())] for s, per in out.items()}
