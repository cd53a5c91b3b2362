"""Versioned, atomic files: checkpoints of meta and adapted utilities, and the cached driver data.

Every file is written to a temporary file in the same folder, flushed to disk and renamed over
the target, so a crash during a save never leaves a broken file in place of a good one.
Loading checks the format, its version and the scenario, and fails with one line
(:class:`CheckpointError`) that says what is wrong.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from typing import TYPE_CHECKING

import torch

from . import __version__
from .config import SECTIONS, Config, ConfigError, config_from_json_dict, torch_load_quietly
from .learn.data import Records
from .learn.engagement import Engaged, leaves_of, params_of_leaves

if TYPE_CHECKING:
    from .drive.pilot.recording import Recording

CHECKPOINT_FORMAT = "torchstack-checkpoint"
PROFILE_FORMAT = "torchstack-profile"
DATA_FORMAT = "torchstack-trees"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint or data file cannot be used; the message says why."""


def save_atomic(obj, path: str) -> None:
    """``torch.save`` to ``path`` atomically (temporary file + fsync + rename)."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".pt", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


TORCH_ZIP = b"PK\x03\x04"
"""How every file :func:`save_atomic` writes begins (``torch.save``'s zip archive)."""


def _load(path: str, what: str) -> dict:
    """The dict in the torchstack file ``path``; CheckpointError in one line, in the user's terms (never the
    text of torch's or pickle's exception), where it is missing, empty, not such a file, or cut or damaged."""
    noun = "drive recording" if what == "recording" else what
    if not os.path.exists(path):
        raise CheckpointError(f"{what} {path!r} does not exist")
    if not os.path.isfile(path):
        raise CheckpointError(f"{what} {path!r} is not a file")
    try:
        obj = torch_load_quietly(path)
    except Exception:  # truncated, corrupt, or not a torch file at all
        with open(path, "rb") as f:
            head = f.read(len(TORCH_ZIP))
        if not head:
            raise CheckpointError(f"{what} {path!r} is empty") from None
        if head != TORCH_ZIP:  # a text file, or anything else torch.save did not write
            raise CheckpointError(f"{what} {path!r} is not a torchstack {noun}") from None
        raise CheckpointError(f"{what} {path!r} is truncated or corrupt") from None
    if not isinstance(obj, dict):
        raise CheckpointError(f"{what} {path!r} is not a torchstack {noun}")
    return obj


def make_checkpoint(kind: str, config: Config, utility: torch.Tensor, **extra) -> dict:
    """A checkpoint payload: ``kind`` is ``meta`` or ``adapted``; ``utility [S, mL, mF]``."""
    return {"format": CHECKPOINT_FORMAT, "format_version": FORMAT_VERSION, "package_version": __version__,
            "kind": kind, "config": config.to_dict(), "seed": config.scenario.seed,
            "utility": utility.detach().cpu(), **extra}


def model_checkpoint(kind: str, config: Config, model, params: torch.Tensor, **extra) -> dict:
    """A checkpoint of a driver model's parameters (``torchstack.learn.models``): the utility table it
    gives (``utility``, what the planner uses), the model's name (``model``) and, for the
    structured models, their coefficients w (``coefficients [6]``), the residual model's
    ``residual [S, mL, mF]`` (what adaptation starts from) and, where they learn her engagement
    (SPEC 17), ``engagement [T]`` (s_t) with its logits ``engagement_logit [T]``."""
    return make_checkpoint(kind, config, model.utility(params), model=model.kind, **model.checkpoint_fields(params),
                           **extra)


LAYOUT_KEYS = ("obstacles", "traffic")
"""The scenario keys of a layout: a checkpoint meta-trained on random layouts (``layouts.count`` > 0) is
used on any layout, so these may differ from its own (docs/configuration.md)."""


def check_scenario(path: str, cfg: Config, expect_scenario: dict) -> None:
    """Refuse (one line) a checkpoint whose config ``cfg`` was made for another scenario than
    ``expect_scenario`` (a config's dict); the layout may differ where it was meta-trained on random layouts."""
    free = (*SECTIONS, "seed", *(LAYOUT_KEYS if cfg.layouts.count else ()))
    mine = {k: v for k, v in cfg.to_dict().items() if k not in free}
    want = {k: v for k, v in expect_scenario.items() if k not in free}
    diff = sorted(k for k in set(mine) | set(want) if mine.get(k) != want.get(k))
    if diff:
        raise CheckpointError(f"checkpoint {path!r} was made for another scenario (differs in: {', '.join(diff)})")


def load_checkpoint(path: str, expect_scenario: dict | None = None, kind: str | None = None) -> dict:
    """Load and check a checkpoint; returns the payload with ``config`` as a :class:`Config`.

    ``expect_scenario`` (a config's dict): the scenario it must have been made for; the layout
    (:data:`LAYOUT_KEYS`) may differ where it was meta-trained on random layouts.

    ``model`` is ``tabular`` for files written before there were two models; ``params`` is what
    the driver model works on: the ``coefficients`` of a ``features`` checkpoint, else the utility.
    """
    ck = _load(path, "checkpoint")
    if ck.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path!r} is not a torchstack checkpoint")
    if ck.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path!r} has format version {ck.get('format_version')}, "
                              f"this torchstack {__version__} reads version {FORMAT_VERSION}")
    if kind is not None and ck.get("kind") != kind:
        raise CheckpointError(f"checkpoint {path!r} holds a {ck.get('kind')} utility, expected a {kind} utility")
    try:
        cfg = config_from_json_dict(ck["config"])
    except (ConfigError, KeyError, TypeError) as e:
        raise CheckpointError(f"checkpoint {path!r} has an invalid config ({e})") from None
    if expect_scenario is not None:
        check_scenario(path, cfg, expect_scenario)
    u = ck.get("utility")
    S = cfg.scenario.num_states
    if not isinstance(u, torch.Tensor) or tuple(u.shape) != (S, 6, 6):
        raise CheckpointError(f"checkpoint {path!r} holds no utility of shape [{S}, 6, 6]")
    ck.setdefault("model", "tabular")
    if ck["model"] in ("features", "residual"):
        w = ck.get("coefficients")
        if not isinstance(w, torch.Tensor) or tuple(w.shape) != (6,) or not bool(torch.isfinite(w).all()):
            raise CheckpointError(f"checkpoint {path!r} is a {ck['model']} checkpoint without valid coefficients")
        ck["params"] = w
        if ck["model"] == "residual":
            r = ck.get("residual")
            if not isinstance(r, torch.Tensor) or tuple(r.shape) != (S, 6, 6) or not bool(torch.isfinite(r).all()):
                raise CheckpointError(f"checkpoint {path!r} is a residual checkpoint without a valid residual "
                                      f"[{S}, 6, 6]")
            ck["params"] = (w, r)
        if cfg.train.engagement == "learned":  # her engagement s_t (SPEC 17)
            ck["params"] = _engaged(path, ck, ck["params"], cfg.scenario.horizon)
    elif ck["model"] == "tabular":
        ck["params"] = u
    else:
        raise CheckpointError(f"checkpoint {path!r} holds an unknown driver model {ck['model']!r}")
    _plan_choice(path, ck, S, cfg.scenario.horizon)
    if cfg.train.model != ck["model"]:  # a file from before train.model existed: its model is the one it holds
        import dataclasses
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, model=ck["model"]))
    ck["config"] = cfg
    return ck


def _plan_choice(path: str, ck: dict, S: int, T: int) -> None:
    """An adapted checkpoint's guarded choice (issue 29): ``plan_kappa`` in [0, 1] (1: the adapted model plans), and
    below 1 the chosen plan's ``plan_utility [S, 6, 6]`` and ``plan_sigma [T]``; refused in one line where damaged."""
    kappa = ck.get("plan_kappa")
    if kappa is None or (isinstance(kappa, float) and kappa == 1.0):
        return
    u, s = ck.get("plan_utility"), ck.get("plan_sigma")
    if not isinstance(kappa, float) or not 0.0 <= kappa < 1.0 or not isinstance(u, torch.Tensor) \
            or tuple(u.shape) != (S, 6, 6) or not bool(torch.isfinite(u).all()) or not isinstance(s, torch.Tensor) \
            or tuple(s.shape) != (T,) or not bool(((s >= 0) & (s <= 1)).all()):
        raise CheckpointError(f"checkpoint {path!r} has a damaged plan choice (plan_kappa {kappa!r}; expected a number "
                              f"in [0, 1], below 1 with plan_utility [{S}, 6, 6] and plan_sigma [{T}] in [0, 1])")


def _engaged(path: str, ck: dict, core, T: int):
    s, rho = ck.get("engagement"), ck.get("engagement_logit")
    if not isinstance(s, torch.Tensor) or tuple(s.shape) != (T,) or not bool(((s > 0) & (s < 1)).all()):
        raise CheckpointError(f"checkpoint {path!r} learns her engagement but holds no valid engagement [{T}] "
                              "of probabilities in (0, 1)")
    if not isinstance(rho, torch.Tensor) or tuple(rho.shape) != (T,) or not bool(torch.isfinite(rho).all()):
        rho = torch.logit(s.double())  # a file that keeps s_t alone
    return Engaged(core, rho)


# --------------------------------------------------------------------------- the driver data


def data_key(config: Config) -> str:
    """Hash of everything the trees depend on: the scenario (seed included) and the tree options."""
    d = config.to_dict()
    key = {k: v for k, v in d.items() if k not in SECTIONS}
    key["trees_per_type"] = config.train.trees_per_type
    key["driver_action"] = config.train.driver_action
    if config.layouts.active:  # where the trees are drawn (the scenario's own still road keeps earlier files' keys)
        key["layouts"] = d["layouts"]
    if key.get("lane_change") == "paper":  # SPEC 2's rule: the key of the files written before the option existed
        del key["lane_change"]
    key["format_version"] = FORMAT_VERSION
    for t in key["driver_types"]:  # a utility table counts by its contents, not by where it is kept
        if "utility" in t:
            t["utility"] = _file_digest(t["utility"])
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def _file_digest(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def data_path(folder: str, config: Config) -> str:
    return os.path.join(folder, f"trees-{data_key(config)}.pt")


def save_records(path: str, records: Records, config: Config) -> None:
    save_atomic({"format": DATA_FORMAT, "format_version": FORMAT_VERSION, "package_version": __version__,
                 "key": data_key(config), "config": config.to_dict(), "records": records.to_dict()}, path)


def load_records(path: str, config: Config) -> Records:
    """Reload cached trees; refuses a file made from another config."""
    d = _load(path, "data file")
    if d.get("format") != DATA_FORMAT or d.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"data file {path!r} is not a torchstack tree file of version {FORMAT_VERSION}")
    if d.get("key") != data_key(config):
        raise CheckpointError(f"data file {path!r} was made from another config")
    return Records(**d["records"])


# --------------------------------------------------------------------------- driver profiles (SPEC 12)


def save_profile(path: str, assistant, driver_type: int, source: str | None = None) -> None:
    """One driver's profile, atomically: her rows (x, announced u, b) of every drive so far with the
    plans they were answered under, the parameters adapted on them (and log lambda-hat), and how
    many drives they come from; the next
    drive starts from it (``--profile``). ``driver_type`` is 0-based; the file says it 1-based."""
    params, log_lam = assistant.theta
    leaves = leaves_of(params)
    save_atomic({"format": PROFILE_FORMAT, "format_version": FORMAT_VERSION, "package_version": __version__,
                 "model": assistant.model.kind, "scenario": _scenario_of(assistant.tables.config),
                 "driver_type": driver_type + 1, "drives": assistant.drives, "source": source,
                 "rows": {k: v.detach().cpu() for k, v in assistant.rows.to_dict().items()},
                 "params": [p.detach().cpu() for p in leaves], "log_lam": log_lam.detach().cpu(),
                 "policies": assistant.policies.detach().cpu(), "row_plan": assistant.row_plan.cpu(),
                 "plan_steps": assistant.plan_steps.cpu(), "engaged": isinstance(params, Engaged)}, path)


def _scenario_of(scenario) -> dict:
    return {k: v for k, v in Config(scenario=scenario).to_dict().items() if k not in (*SECTIONS, "seed")}


def load_profile(path: str, model, tables, driver_type: int | None = None) -> dict:
    """A profile written by :func:`save_profile`, checked against the driver model, the scenario and
    (if given, 0-based) the driver type: ``{"rows": Records, "theta": (params, log_lam), "drives": n,
    "policies": [P, T, S, mL], "row_plan": [N], "plan_steps": [P], "driver_type": k}``."""
    d = _load(path, "profile")
    if d.get("format") != PROFILE_FORMAT or d.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"profile {path!r} is not a torchstack driver profile of version {FORMAT_VERSION}")
    if d.get("model") != model.kind:
        raise CheckpointError(f"profile {path!r} was learned with the {d.get('model')} model, not {model.kind}")
    if d.get("scenario") != _scenario_of(tables.config):
        raise CheckpointError(f"profile {path!r} was made for another scenario")
    if driver_type is not None and d.get("driver_type") != driver_type + 1:
        raise CheckpointError(f"profile {path!r} is of driver type {d.get('driver_type')}, not {driver_type + 1}")
    engaged = bool(d.get("engaged", False))  # a profile written before the key: s fixed at sigma
    if engaged != bool(getattr(model, "engaged", False)):
        raise CheckpointError(f"profile {path!r} was learned with her engagement " + ("learned" if engaged else "fixed")
                              + ", the checkpoint's model has it " + ("fixed" if engaged else "learned"))
    dev = tables.next_state.device
    params = params_of_leaves([p.to(dev) for p in d["params"]], engaged)
    rows = Records(**{k: v.to(dev) for k, v in d["rows"].items()})
    return {"rows": rows, "theta": (params, d["log_lam"].to(dev)), "drives": int(d["drives"]),
            "driver_type": int(d["driver_type"]) - 1, "policies": d["policies"].to(dev),
            "row_plan": d["row_plan"].to(dev),
            "plan_steps": d.get("plan_steps", torch.zeros(d["policies"].shape[0], dtype=torch.long)).to(dev)}


# --------------------------------------------------------------------------- her drive recordings (SPEC 16)


def load_recording(path: str, tables) -> Recording:
    """A recording written by :func:`save_recording`, checked against the scenario of ``tables``;
    CheckpointError in one line for a file that is missing, truncated, foreign, or of another scenario."""
    from .drive.pilot.recording import Recording, RecordingError
    d = _load(path, "recording")
    try:
        return Recording.from_payload(d, tables)
    except RecordingError as e:
        raise CheckpointError(f"recording {path!r} {e}") from None


def open_recording(path: str, tables) -> Recording:
    """``--record FILE``: the recording to go on with (checked before any drive; never overwritten when
    it cannot be read), or a new one where the file does not exist yet (its folder must be writable)."""
    from .drive.pilot.recording import Recording
    if os.path.exists(path):
        return load_recording(path, tables)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
        raise CheckpointError(f"recording {path!r}: its folder does not exist or is not writable")
    return Recording(tables)


def save_recording(path: str, recording: Recording) -> None:
    save_atomic(recording.payload(__version__), path)


def check_continues(path: str, recording: Recording, ck: dict) -> None:
    """Going on from a recording's parameters needs the meta model its last drive began from."""
    from .drive.pilot.session import meta_digest
    last = recording.drives[-1] if recording.drives else None
    if last is not None and last["meta"] != meta_digest(ck):
        raise CheckpointError(f"recording {path!r} was learned from another meta checkpoint ({last['source']}); "
                              "drive with that one, or adapt this one to her drives: adapt.py --drives FILE")
