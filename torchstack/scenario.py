"""Old path of :mod:`torchstack.game.scenario` (moved in issue 25), kept for one release."""
from ._moved import reexport

reexport(__name__)
