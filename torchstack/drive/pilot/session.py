"""A person's drives with a meta checkpoint's assistant (SPEC 16): the online assistant of a checkpoint and
the report of her coefficients (``drive.py``, ``adapt.py --drives``). The recording's format is
:mod:`torchstack.drive.pilot.recording`'s, the drive :mod:`torchstack.drive.pilot.person`'s; reading and
writing the files is the shell's (:mod:`torchstack.checkpoint`)."""
from __future__ import annotations

from ...game.distributed import LOCAL
from ...game.scenario import COEFFICIENTS
from ...game.solver import LeaderSolverOptions
from ...learn.models import driver_model, params_to
from ..online.assistant import OnlineAssistant
from .person import params_digest


def online_assistant(config, ck: dict, tables, state: dict | None = None, parallel=None, model=None,
                     road=None) -> OnlineAssistant:
    """The online assistant (SPEC 12) of a meta checkpoint ``ck`` on ``tables`` (of ``config``'s scenario), going
    on from ``state`` (a profile's or a recording's: her rows, their plans, her parameters; default: none yet);
    ``road``: the road it drives among traffic on (default: the scenario's)."""
    model = model or driver_model(ck["model"], tables, config.train)
    return OnlineAssistant(tables, model, params_to(ck["params"], tables.next_state.device), config.online,
                           config.adapt, config.plan, LeaderSolverOptions.from_config(config.solver),
                           parallel=parallel or LOCAL, road=road, **(state or {}))


def meta_digest(ck: dict) -> str:
    return params_digest(ck["model"], ck["params"])


def coefficient_lines(model, params, params_meta, tables, twin: int | None = None) -> list[str]:
    """Her coefficients beside the meta model's (and, for a simulated twin, 0-based, her true ones)."""
    if model.kind == "tabular":
        return ["coefficients: the tabular model has none (its utility table is adapted whole)"]
    from ...learn.features import true_coefficients
    w, w_meta = model.coefficients(params).tolist(), model.coefficients(params_meta).tolist()
    true = None
    if twin is not None and tables.config.driver_types[twin].has_coefficients:
        true = true_coefficients(tables)[twin].tolist()
    lines = ["coefficients (hers, adapted; meta" + ("; her twin's true):" if true else "):")]
    for i, name in enumerate(COEFFICIENTS):
        lines.append(f"  {name} = {w[i]:.3f} (meta {w_meta[i]:.3f}" + (f"; true {true[i]:g})" if true else ")"))
    s_line = engagement_line(model, params, params_meta, None if twin is None else tables.config.driver_sigma(twin))
    return lines if s_line is None else lines + [s_line]


def engagement_line(model, params, params_meta, sigma=None) -> str | None:
    """Her engagement s_t, adapted, beside her decision indicator ``sigma`` (where known) and the meta model's
    (SPEC 17); None where the model keeps s at the scenario's sigma."""
    s_hat, s_meta = model.engagement(params), model.engagement(params_meta)
    if s_hat is None:
        return None
    head = "engagement s_t (adapted; her sigma; meta): " if sigma is not None else "engagement s_t (adapted; meta): "
    marks = [f"{int(b)}; " for b in sigma] if sigma is not None else [""] * len(s_hat)
    return head + ", ".join(f"t{t} {a:.2f} ({b}{m:.2f})" for t, (a, b, m)
                            in enumerate(zip(s_hat.tolist(), marks, s_meta.tolist())))
