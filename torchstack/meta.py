"""Old path of :mod:`torchstack.learn.meta` (moved in issue 25), kept for one release."""
from ._moved import reexport

reexport(__name__)
