"""Old path of :mod:`torchstack.learn.adaptation` (moved in issue 25), kept for one release."""
from ._moved import reexport

reexport(__name__)
