"""Her recorded drives (SPEC 16), the format of ``drive.py --record FILE`` (docs/formats.md): the rows of
every drive with the plans they were answered under, the layout, the parameters after each step.

Pure: :class:`Recording` is built row by row (:meth:`~Recording.begin`, :meth:`~Recording.add`,
:meth:`~Recording.end`), turned into the dict the shell writes (:meth:`~Recording.payload`) and read back
from one, checked (:meth:`Recording.from_payload`, :class:`RecordingError`). A recording is data: its
rows as the online loss takes them (:meth:`~Recording.loss_rows`) or as an assistant's state to go on
from (:meth:`~Recording.assistant_state`). A recording keeps no name of the person who drove.
"""
from __future__ import annotations

import math

import torch

from ...config import SECTIONS, Config, goal_plain
from ...game.scenario import Tables, state_of
from ...learn.data import Records
from ...learn.engagement import Engaged, leaves_of, params_of_leaves
from ...learn.rows import drive_rows

FORMAT, VERSION = "torchstack-drives", 1
COLUMNS = {"drive": torch.long, "step": torch.long, "state": torch.long, "leader": None, "assistant": torch.long,
           "action": torch.long, "plan": torch.long, "explored": torch.bool, "fallback": torch.bool,
           "timed_out": torch.bool, "next_state": torch.long, "coefficients": None, "log_lam": None}
"""The per-row columns (``None``: float64); docs/formats.md says what each holds."""


class RecordingError(ValueError):
    """A recording that cannot be used; the message says why (without the file's name)."""


def _broken(why: str) -> RecordingError:
    return RecordingError(f"is broken: {why}")


def scenario_of(config) -> dict:
    """The scenario a recording was driven on: the config without its option tables and seed."""
    return {k: v for k, v in Config(scenario=config).to_dict().items() if k not in (*SECTIONS, "seed")}


class Recording:
    """Her drives on one scenario: ``drives`` (one dict per drive), ``rows`` (the columns of
    :data:`COLUMNS`, one entry per step), ``policies [P, T, S, mL]`` and ``plan_steps [P]`` (the plans
    the rows were answered under), ``model``, ``params`` and ``log_lam`` (the parameters after the last row)."""

    def __init__(self, tables: Tables):
        cfg = tables.config
        self.tables, self.scenario = tables, scenario_of(cfg)
        S, mL = tables.next_state.shape[:2]
        self.drives: list[dict] = []
        self.rows = {k: torch.zeros((0, mL) if k == "leader" else (0, 6) if k == "coefficients" else (0,),
                                    dtype=dt or torch.float64) for k, dt in COLUMNS.items()}
        self.policies = torch.zeros(0, len(cfg.sigma), S, mL, dtype=torch.float64)
        self.plan_steps = torch.zeros(0, dtype=torch.long)
        self.model, self.params, self.log_lam = None, [], torch.tensor(math.log(cfg.lam))
        self.engaged = False
        """Whether ``params`` end with the logits of her engagement s_t (a model that learns it, SPEC 17)."""

    def __len__(self) -> int:
        return self.rows["drive"].shape[0]

    def begin(self, start: int, source: str | None, meta: str, model: str, twin: int | None = None,
              step_time: float | None = None) -> int:
        """A new drive from flat state ``start`` (``meta``: the digest of the meta model it starts from,
        ``twin``: a simulated type 0-based, or None for a person); returns its number (1-based)."""
        cfg = self.tables.config
        self.drives.append({"drive": len(self.drives) + 1, "start": list(state_of(cfg, start)),
                            "obstacles": [list(o) for o in cfg.obstacles], "traffic": [list(v) for v in cfg.traffic],
                            "goal": goal_plain(cfg.goal), "source": source, "meta": meta, "model": model,
                            "twin": None if twin is None else twin + 1, "step_time": step_time,
                            "steps": 0, "outcome": "driving"})
        self.model = model
        return len(self.drives)

    def add(self, row, theta) -> None:
        """One row (a :class:`~torchstack.drive.pilot.person.Row`) of the current drive (the last begun; its number
        here is the recording's own) and the parameters ``theta = (params, log_lam)`` after it."""
        index = self._plan_index(row.plan.detach().cpu(), row.plan_step)
        c = row.coefficients
        new = {"drive": len(self.drives), "step": row.step, "state": row.state,
               "leader": row.announced.detach().cpu()[None],
               "assistant": row.assistant, "action": row.action, "plan": index, "explored": row.explored,
               "fallback": row.fallback, "timed_out": row.timed_out, "next_state": row.next_state,
               "coefficients": [[math.nan] * 6 if c is None else list(c)], "log_lam": row.log_lam}
        for k, v in new.items():
            v = v if isinstance(v, torch.Tensor) else torch.tensor(v if k in ("leader", "coefficients") else [v],
                                                                   dtype=self.rows[k].dtype)
            self.rows[k] = torch.cat([self.rows[k], v.to(self.rows[k].dtype)])
        self.drives[-1]["steps"] += 1
        self.keep(theta)

    def keep(self, theta) -> None:
        params, log_lam = theta
        self.engaged = isinstance(params, Engaged)
        self.params, self.log_lam = [p.detach().cpu() for p in leaves_of(params)], log_lam.detach().cpu()

    def end(self, outcome: str, theta) -> None:
        """Close the current drive: how it ended (``goal``, ``crash``, ``limit``, ``quit``, ``script``)."""
        self.drives[-1]["outcome"] = outcome
        self.keep(theta)

    def _plan_index(self, plan: torch.Tensor, step: int) -> int:
        if self.policies.shape[0]:
            same = ((self.policies - plan).abs().flatten(1).amax(1) <= 1e-12) & (self.plan_steps == step)
            if bool(same.any()):
                return int(same.nonzero()[0, 0])
        self.policies = torch.cat([self.policies, plan[None].to(self.policies.dtype)])
        self.plan_steps = torch.cat([self.plan_steps, torch.tensor([step])])
        return self.policies.shape[0] - 1

    def payload(self, package_version: str) -> dict:
        return {"format": FORMAT, "format_version": VERSION, "package_version": package_version,
                "scenario": self.scenario, "model": self.model, "drives": self.drives, "rows": dict(self.rows),
                "policies": self.policies, "plan_steps": self.plan_steps, "params": self.params,
                "log_lam": self.log_lam, "engaged": self.engaged}

    @classmethod
    def from_payload(cls, d, tables: Tables) -> "Recording":
        """A recording read back, checked against ``tables`` (the scenario it must have been driven on)."""
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise RecordingError("is not a torchstack drive recording")
        if d.get("format_version") != VERSION:
            raise RecordingError(f"has format version {d.get('format_version')}, this torchstack reads {VERSION}")
        rec = cls(tables)
        if d.get("scenario") != rec.scenario:
            raise RecordingError("was driven on another scenario (a recording holds one road and its layout)")
        try:
            rec._fill(d)
        except RecordingError:
            raise
        except KeyError as e:  # a field the format has is missing
            raise RecordingError(f"is broken: it has no {e.args[0]!r} field") from None
        except (TypeError, ValueError, AttributeError, IndexError, RuntimeError):  # a field of another kind
            raise RecordingError("is broken: a field does not hold what a drive recording holds") from None
        return rec

    def _fill(self, d: dict) -> None:
        S, mL = self.tables.next_state.shape[:2]
        rows = d["rows"]
        if set(rows) != set(COLUMNS):
            raise _broken(f"its rows have the columns {sorted(rows)}")
        N = rows["drive"].shape[0]
        for k, dt in COLUMNS.items():
            v = rows[k]
            want = (N, mL) if k == "leader" else (N, 6) if k == "coefficients" else (N,)
            if not isinstance(v, torch.Tensor) or tuple(v.shape) != want or v.dtype != (dt or torch.float64):
                raise _broken(f"column {k} is not a {want} tensor of {dt or torch.float64}")
        P = d["policies"].shape[0]
        if tuple(d["policies"].shape) != (P, *self.policies.shape[1:]) or tuple(d["plan_steps"].shape) != (P,):
            raise _broken(f"its plans are not [P, {', '.join(map(str, self.policies.shape[1:]))}]")
        drives = list(d["drives"])
        checks = {"drive": (1, len(drives)), "state": (0, S - 1), "next_state": (0, S - 1), "plan": (0, P - 1),
                  "action": (0, 5), "assistant": (0, mL - 1), "step": (0, 10 ** 9)}
        for k, (lo, hi) in checks.items():
            if N and not (int(rows[k].min()) >= lo and int(rows[k].max()) <= hi):
                raise _broken(f"column {k} is outside {lo}..{hi}")
        u = rows["leader"]
        if N and not (bool((u >= -1e-9).all()) and bool(((u.sum(1) - 1).abs() <= 1e-6).all())):
            raise _broken("an announced strategy is not a distribution")
        if [int(dr["drive"]) for dr in drives] != list(range(1, len(drives) + 1)):
            raise _broken("its drives are not numbered 1..D")
        if any(int((rows["drive"] == dr["drive"]).sum()) != int(dr["steps"]) for dr in drives):
            raise _broken("its drives' step counts differ from their rows")
        if N and bool((rows["drive"][1:] < rows["drive"][:-1]).any()):
            raise _broken("its rows are not in the order of the drives")
        self.drives, self.rows = drives, {k: rows[k] for k in COLUMNS}
        self.policies, self.plan_steps = d["policies"].to(torch.float64), d["plan_steps"].to(torch.long)
        self.model, self.params, self.log_lam = d["model"], list(d["params"]), d["log_lam"].reshape(())
        self.engaged = bool(d.get("engaged", False))  # a file written before the key: s fixed at sigma
        if self.engaged and len(self.params) < 2:
            raise _broken("it says her engagement is learned but holds no logits of it")
        if drives and not all(isinstance(p, torch.Tensor) and bool(torch.isfinite(p).all()) for p in self.params):
            raise _broken("its parameters are not finite tensors")

    # ------------------------------------------------------------------ the rows as data

    def records(self, device=None) -> Records:
        """Her rows as :class:`~torchstack.learn.data.Records` (``tree`` = drive index from 0, ``t`` = 0,
        ``driver_type`` 0: a person has no type; ``step`` the episode step)."""
        r = {k: v.to(device) for k, v in self.rows.items()}
        zero = torch.zeros_like(r["drive"])
        return Records(zero, r["drive"] - 1, zero, r["state"], r["leader"], r["action"], step=r["step"])

    def loss_rows(self, device=None) -> tuple:
        """The rows as :func:`~torchstack.learn.rows.online_loss` takes them (each against its plan)."""
        mF = self.tables.next_state.shape[2]
        return drive_rows(self.records(device), self.policies.to(device), self.rows["plan"].to(device), mF,
                          self.plan_steps.to(device))

    def assistant_state(self, device=None) -> dict:
        """What an :class:`~torchstack.drive.online.assistant.OnlineAssistant` goes on from: her rows, their
        plans, the number of drives and the parameters after the last row (empty before any drive)."""
        if not self.drives:
            return {}
        params = params_of_leaves([p.to(device) for p in self.params], self.engaged)
        return {"rows": self.records(device), "theta": (params, self.log_lam.to(device)),
                "drives": len(self.drives), "policies": self.policies.to(device),
                "row_plan": self.rows["plan"].to(device), "plan_steps": self.plan_steps.to(device)}
