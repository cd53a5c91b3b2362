"""Shared pieces of the command-line shells: one-line errors with exit status 2, devices, parsing."""
from __future__ import annotations

import argparse
import os
import sys

import torch

from .config import ConfigError
from .game.scenario import state_index

EXIT_USAGE = 2


class UsageError(Exception):
    """A user mistake: printed as one line, exit status 2, nothing written."""


class Parser(argparse.ArgumentParser):
    """argparse that reports a bad argument in one line (no usage dump) with exit status 2."""

    def error(self, message):
        from .game.distributed import is_first_process
        if not is_first_process():
            end_worker(EXIT_USAGE, quiet=True)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")

    def parse_args(self, args=None, namespace=None):
        """The arguments; ``--task NAME`` (:func:`add_world_arg`) becomes the override ``highway.task=NAME``."""
        ns = super().parse_args(args, namespace)
        if getattr(ns, "task", None) is not None:
            from .worlds import TASKS, world_tasks
            if ns.task not in world_tasks(ns.sim):
                where = ", ".join(f"--sim {w}" for w, tasks in TASKS.items() if ns.task in tasks)
                self.error(f"--task {ns.task}: --sim {ns.sim} has no such task of its own (it runs with {where})")
            ns.set = [*ns.set, f"{ns.sim}.task={ns.task}"]
        return ns


USAGE_GRACE_S = 60
"""How long a process of a launch other than rank 0 waits before it leaves on a user mistake:
rank 0 prints the mistake and leaves first, and torchrun then ends the others. Had one of them
left first, torchrun would have ended rank 0 before it printed (seen under load in CI)."""


def end_worker(code: int, quiet: bool = False) -> None:
    """Leave a process of a torchrun launch: its streams flushed, by ``os._exit`` (the interpreter's
    finalization, where a native thread of torch.distributed still alive aborts the process with
    "terminate called without an active exception", is not run; its process group is already
    destroyed). ``quiet``: a rank other than 0 on a user mistake, which waits for torchrun to end it
    (:data:`USAGE_GRACE_S`). In plain python it returns."""
    from .game.distributed import is_worker_of_many
    if not is_worker_of_many():
        return
    sys.stdout.flush()
    sys.stderr.flush()
    if quiet:
        import time
        time.sleep(USAGE_GRACE_S)
    os._exit(code)


def add_common_args(p: argparse.ArgumentParser, checkpoint_config: bool) -> None:
    """--config, --set, --data-dir and --device, shared by the commands.

    With ``checkpoint_config`` (adapt.py, evaluate.py) the scenario comes from the checkpoint and
    --config/--set scenario keys are only checked against it; adapt.* / plan.* / online.* / solver.* keys
    override.
    """
    if checkpoint_config:
        p.add_argument("--config", help="config file the checkpoint must match (its scenario is checked)")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override adapt.* / plan.* / online.* / solver.* options, or scenario keys the "
                            "checkpoint must match")
    else:
        p.add_argument("--config", help="JSON or TOML config file (scenario keys, [train], [adapt], [plan], [online], "
                                             "[solver])")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a config value, e.g. --set lam=5 --set train.alpha=0.02 (repeatable)")
    p.add_argument("--data-dir", default="data", help="where the decision trees are cached (default data/)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    add_threads_arg(p)


def add_threads_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=int, help="torch's CPU threads (default 1, or OMP_NUM_THREADS where set: the "
                                               "package's tensors are small, and two threads beside another CPU job "
                                               "run many times slower than one; docs/performance.md)")


def set_threads(requested: int | None, say=None) -> int:
    """torch's intra-op CPU threads for a command: ``--threads`` where given, else ``OMP_NUM_THREADS`` where set,
    else 1 (docs/performance.md, "Threads": one thread keeps its speed beside another CPU job, two collapse; the
    choice never depends on the machine's load, so that a seed's results do not either); told to ``say``."""
    if requested is not None and requested < 1:
        raise UsageError(f"--threads {requested}: expected 1 or more")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if requested is not None:
        n, why = requested, "--threads"
    elif os.environ.get("OMP_NUM_THREADS", "").isdigit() and int(os.environ["OMP_NUM_THREADS"]) >= 1:
        n, why = int(os.environ["OMP_NUM_THREADS"]), "OMP_NUM_THREADS"
    else:
        n, why = 1, "the default: small tensors, and no collapse beside another CPU job"
    torch.set_num_threads(n)
    if say is None:
        from .game.distributed import is_first_process
        say = print if is_first_process() else (lambda *a, **k: None)
    say(f"threads: {n} of {cores} cores ({why})")
    return n


def run_main(prog: str, main) -> None:
    """Call ``main()``; turn user mistakes into one line on stderr and exit status 2.

    Under torchrun every process meets the same mistake; only rank 0 prints it, and the others wait
    for torchrun to end them (:func:`end_worker`). A process of a launch ends by :func:`end_worker`.
    """
    from .checkpoint import CheckpointError
    from .game.distributed import is_first_process
    try:
        code = main() or 0
    except (UsageError, ConfigError, CheckpointError) as e:
        if not is_first_process():
            end_worker(EXIT_USAGE, quiet=True)
        print(f"{prog}: error: {e}", file=sys.stderr)
        code = EXIT_USAGE
    end_worker(code)
    sys.exit(code)


def device_of(name: str) -> torch.device:
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise UsageError(f"--device {name!r} is not a device (try cpu or cuda)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UsageError(f"--device {name}: CUDA is not available on this machine")
    return dev


def parse_state(text: str, scenario) -> int:
    """``p,y,v`` -> flat index; refuses states off the road or inside an obstacle."""
    try:
        pyv = [int(c) for c in text.replace(" ", "").split(",")]
    except ValueError:
        raise UsageError(f"start state {text!r}: expected p,y,v (three integers)") from None
    if len(pyv) != 3:
        raise UsageError(f"start state {text!r}: expected p,y,v (three integers)")
    try:
        s = state_index(scenario, pyv)
    except ValueError as e:
        raise UsageError(f"start state {text!r}: {e}") from None
    if tuple(pyv[:2]) in set(map(tuple, scenario.obstacles)):
        raise UsageError(f"start state {text!r} is inside an obstacle")
    return s


def in_range(*checks) -> None:
    """``(option, value, ok)`` each: a value given (not None) that ``ok`` refuses is a UsageError in one line."""
    for name, value, ok in checks:
        if value is not None and not ok(value):
            raise UsageError(f"{name} {value}: out of range")


def parse_type(text: str, num_types: int) -> int:
    """A driver type as the user sees it (1..N) -> the 0-based index."""
    try:
        n = int(text)
    except ValueError:
        raise UsageError(f"--type {text!r}: expected a driver type number 1..{num_types}") from None
    if not 1 <= n <= num_types:
        raise UsageError(f"--type {n}: expected a driver type number 1..{num_types}")
    return n - 1


def add_world_arg(p: argparse.ArgumentParser, what: str) -> None:
    """``--sim NAME``: the world (:mod:`torchstack.worlds`) where the drives run."""
    from .worlds import WORLDS
    names = ", ".join(f"{n} ({title})" for n, (_, title, _) in WORLDS.items())
    p.add_argument("--sim", choices=tuple(WORLDS), default="grid",
                   help=f"{what}: {names}; the assistant plans on the game's abstraction of each state there")
    from .worlds import TASKS
    p.add_argument("--task", choices=sorted({t for tasks in TASKS.values() for t in tasks}),
                   help="a simulator's own task: with --sim highway, highway-env's exit-v0 or merge-v0, its road, cars "
                        "and resets (the same as --set highway.task=NAME; with --config configs/NAME.toml, its road)")



def world_of(name: str, config, device="cpu"):
    """The world ``name`` for ``config`` (:func:`torchstack.worlds.make_world`); a missing optional extra is a
    one-line UsageError naming its install command."""
    from .worlds import make_world
    try:
        return make_world(name, config, device)
    except ImportError as e:
        raise UsageError(str(e)) from None


def check_window() -> None:
    """UsageError in one line where ``drive.py`` cannot open a window: pygame-ce missing, or no display."""
    from .drive.pilot.window import has_display, require_pygame
    try:
        require_pygame()
    except ImportError as e:
        raise UsageError(str(e)) from None
    if not has_display():
        raise UsageError("no display to open a window on: drive on a desktop (DISPLAY set), under xvfb-run, or "
                         "play a key file without a window: --keys FILE")


def open_window(scenario, picture: bool = False):
    """The pilot's :class:`~torchstack.drive.pilot.window.Window` for ``scenario``; UsageError in one line where SDL
    finds no usable display."""
    from .drive.pilot.window import Window
    try:
        return Window(scenario, picture=picture)
    except Exception as e:  # pygame.error: SDL found no usable display
        raise UsageError(f"cannot open a window ({e}): play a key file without one: --keys FILE --headless") from None


def writable_dir(path: str, what: str) -> str:
    """Create ``path`` if needed and check that it can be written; UsageError otherwise."""
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise UsageError(f"{what} {path!r} cannot be created ({e.strerror})") from None
    if not os.access(path, os.W_OK):
        raise UsageError(f"{what} {path!r} is not writable")
    return path


def writable_file(path: str, what: str) -> str:
    """Check that ``path`` can be written (its folder exists or can be made and is writable)."""
    folder = os.path.dirname(os.path.abspath(path))
    writable_dir(folder, f"folder of {what}")
    if os.path.isdir(path):
        raise UsageError(f"{what} {path!r} is a folder")
    return path


def load_meta_checkpoint(path: str, config_file: str | None, overrides: list[str]):
    """Load a meta checkpoint; with a config file or overrides, its scenario must match them (a
    checkpoint meta-trained on random layouts: but for the layout, ``obstacles`` and ``traffic``, which
    the command then drives on). Scenario overrides without a config file change the checkpoint's own.

    Returns ``(checkpoint, config)``: the checkpoint's config with the ``adapt.*`` / ``plan.*`` /
    ``online.*`` / ``solver.*`` / ``highway.*`` / ``sumo.*`` overrides applied, the layout given, and
    ``layouts.count`` 0: her trees are drawn on the road she drives.
    """
    import dataclasses

    from .checkpoint import LAYOUT_KEYS, check_scenario, load_checkpoint
    from .config import load_config
    if not os.path.exists(path):
        raise UsageError(f"checkpoint {path!r} does not exist (train one with: python train.py)")
    expect = None
    scenario_overrides = [o for o in overrides
                          if not o.split("=", 1)[0].startswith(("adapt.", "plan.", "online.", "solver.", "train.",
                                                                "layouts.", "highway.", "sumo."))]
    ck = load_checkpoint(path, kind="meta")
    config = ck["config"]
    if config_file or scenario_overrides:
        expect = load_config(config_file, scenario_overrides, base=None if config_file else config)
        check_scenario(path, config, expect.to_dict())
    if expect is not None and config.layouts.count:  # a road it never saw
        config = dataclasses.replace(config, scenario=dataclasses.replace(
            config.scenario, **{k: getattr(expect.scenario, k) for k in LAYOUT_KEYS}).validate())
    config = dataclasses.replace(config, layouts=dataclasses.replace(config.layouts, count=0))
    run = ("adapt", "plan", "online", "solver", "highway", "sumo")  # the options a command may change on a checkpoint
    own = [o for o in overrides if o.split("=", 1)[0].startswith(tuple(name + "." for name in run))]
    if own:
        changed = load_config(None, own)
        config = dataclasses.replace(config, **{name: _merge(getattr(config, name), getattr(changed, name), own,
                                                             name + ".") for name in run}).validate()
    return ck, config


def _merge(base, changed, overrides, prefix):
    import dataclasses
    keys = {o.split("=", 1)[0][len(prefix):] for o in overrides if o.startswith(prefix)}
    return dataclasses.replace(base, **{k: getattr(changed, k) for k in keys})


def read_keys(path: str) -> list[int]:
    """The actions of a key file (:func:`~torchstack.drive.pilot.keys.parse_keys`); UsageError in one line."""
    from .drive.pilot.keys import KeyFileError, parse_keys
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
