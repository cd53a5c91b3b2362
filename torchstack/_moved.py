"""The module paths before the layout of issue 25, kept for one release (docs/architecture.md)."""
from __future__ import annotations

import importlib
import sys
import warnings

OLD_PATHS = {
    "torchstack.scenario": ("torchstack.game.scenario",),
    "torchstack.solver": ("torchstack.game.solver", "torchstack.game.grid", "torchstack.game.stackelberg_lp"),
    "torchstack.distributed": ("torchstack.game.distributed",),
    "torchstack.models": ("torchstack.learn.models",),
    "torchstack.features": ("torchstack.learn.features",),
    "torchstack.meta": ("torchstack.learn.meta",),
    "torchstack.adaptation": ("torchstack.learn.adaptation",),
    "torchstack.data": ("torchstack.learn.data",),
    "torchstack.planning": ("torchstack.drive.planning",),
    "torchstack.online": ("torchstack.drive.online", "torchstack.drive.information", "torchstack.drive.online_assistant"),
    "torchstack.env": ("torchstack.drive.env", "torchstack.drive.vector_env", "torchstack.drive.render",
                       "torchstack.drive.assistant"),
}
"""Each old module path and the modules that now hold what it held (``torchstack.game``, the old FSE
module, is the ``game`` package, which re-exports the FSE's names)."""


def reexport(old: str) -> None:
    """Make the old module ``old`` (being imported) hold every name of its new modules, with a
    DeprecationWarning naming them. An old path with one new module becomes that module itself
    (so that what is set on one is set on the other)."""
    new = OLD_PATHS[old]
    warnings.warn(f"{old} is now {' and '.join(new)}; the old path goes in the next release",
                  DeprecationWarning, stacklevel=3)
    modules = [importlib.import_module(n) for n in new]
    if len(modules) == 1:
        sys.modules[old] = modules[0]
        return
    here = sys.modules[old].__dict__
    for m in reversed(modules):  # the first module's name wins where two hold the same one
        here.update({k: v for k, v in vars(m).items() if not k.startswith("__")})
