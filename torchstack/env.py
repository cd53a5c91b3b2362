"""Old path of :mod:`torchstack.drive.env` and its siblings (moved in issue 25), kept for one release.

``import torchstack.env`` still registers ``torchstack/AssistiveDriving-v0``; its
``StackelbergAssistant.from_checkpoint`` is :func:`torchstack.assistants.load_assistant`.
"""
from ._moved import reexport

reexport(__name__)

from .drive.assistant import StackelbergAssistant as _Assistant  # noqa: E402


class StackelbergAssistant(_Assistant):
    """:class:`torchstack.drive.assistant.StackelbergAssistant` with the old ``from_checkpoint``."""

    @classmethod
    def from_checkpoint(cls, path: str, **kwargs) -> "StackelbergAssistant":
        """:func:`torchstack.assistants.load_assistant` (the same arguments)."""
        from .assistants import load_assistant
        return load_assistant(path, cls=cls, **kwargs)
