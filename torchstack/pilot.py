"""The shell of a person's drives (SPEC 16, ``drive.py`` and ``adapt.py --drives``): key files, the
recording file (read, checked, written atomically; docs/formats.md) and the online assistant of a
meta checkpoint, with the report of her coefficients. The format itself is
:mod:`torchstack.drive.recording`'s, the drive :mod:`torchstack.drive.person`'s."""
from __future__ import annotations

import os

from . import __version__
from .checkpoint import CheckpointError, _load, save_atomic
from .cli import UsageError
from .drive.keys import KeyFileError, parse_keys
from .drive.online_assistant import OnlineAssistant
from .drive.person import params_digest
from .drive.recording import Recording, RecordingError
from .game.scenario import COEFFICIENTS
from .game.solver import LeaderSolverOptions
from .learn.models import driver_model, params_to


def read_keys(path: str) -> list[int]:
    """The actions of a key file (:func:`~torchstack.drive.keys.parse_keys`); UsageError in one line."""
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        raise UsageError(f"key file {path!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UsageError(f"key file {path!r} cannot be read ({getattr(e, 'strerror', None) or e})") from None
    try:
        return parse_keys(text, f"key file {path!r}")
    except KeyFileError as e:
        raise UsageError(str(e)) from None


def load_recording(path: str, tables) -> Recording:
    """A recording written by :func:`save_recording`, checked against the scenario of ``tables``;
    CheckpointError in one line for a file that is missing, truncated, foreign, or of another scenario."""
    d = _load(path, "recording")
    try:
        return Recording.from_payload(d, tables)
    except RecordingError as e:
        raise CheckpointError(f"recording {path!r} {e}") from None


def open_recording(path: str, tables) -> Recording:
    """``--record FILE``: the recording to go on with (checked before any drive; never overwritten when
    it cannot be read), or a new one where the file does not exist yet (its folder must be writable)."""
    if os.path.exists(path):
        return load_recording(path, tables)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
        raise UsageError(f"recording {path!r}: its folder does not exist or is not writable")
    return Recording(tables)


def save_recording(path: str, recording: Recording) -> None:
    save_atomic(recording.payload(__version__), path)


def online_assistant(config, ck: dict, tables, state: dict | None = None, parallel=None, model=None,
                     road=None) -> OnlineAssistant:
    """The online assistant (SPEC 12) of a meta checkpoint ``ck`` on ``tables`` (of ``config``'s scenario), going
    on from ``state`` (a profile's or a recording's: her rows, their plans, her parameters; default: none yet);
    ``road``: the road it drives among traffic on (default: the scenario's)."""
    from .game.distributed import LOCAL
    model = model or driver_model(ck["model"], tables, config.train)
    return OnlineAssistant(tables, model, params_to(ck["params"], tables.next_state.device), config.online,
                           config.adapt, config.plan, LeaderSolverOptions.from_config(config.solver),
                           parallel=parallel or LOCAL, road=road, **(state or {}))


def meta_digest(ck: dict) -> str:
    return params_digest(ck["model"], ck["params"])


def check_continues(path: str, recording: Recording, ck: dict) -> None:
    """Going on from a recording's parameters needs the meta model its last drive began from."""
    last = recording.drives[-1] if recording.drives else None
    if last is not None and last["meta"] != meta_digest(ck):
        raise CheckpointError(f"recording {path!r} was learned from another meta checkpoint ({last['source']}); "
                              "drive with that one, or adapt this one to her drives: adapt.py --drives FILE")


def coefficient_lines(model, params, params_meta, tables, twin: int | None = None) -> list[str]:
    """Her coefficients beside the meta model's (and, for a simulated twin, 0-based, her true ones)."""
    if model.kind == "tabular":
        return ["coefficients: the tabular model has none (its utility table is adapted whole)"]
    from .learn.features import true_coefficients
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
