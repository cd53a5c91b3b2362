"""A person at the keys (SPEC 16): her keys and key files, the window she drives in (pygame-ce, imported
only when a window opens), one drive a step at a time, her recorded drives, and the assistant of a meta
checkpoint with the report of her coefficients. Reading and writing the files is the shell's
(:mod:`torchstack.checkpoint`, :mod:`torchstack.cli`)."""
from .keys import BINDINGS, QUIT_KEYS, KeyFileError, action_of_key, format_keys, legend, parse_keys
from .person import PersonDrive, Row, params_digest, twin_recording
from .recording import Recording, RecordingError
from .session import coefficient_lines, engagement_line, meta_digest, online_assistant

__all__ = ["BINDINGS", "QUIT_KEYS", "KeyFileError", "action_of_key", "format_keys", "legend", "parse_keys",
           "PersonDrive", "Row", "params_digest", "twin_recording", "Recording", "RecordingError",
           "coefficient_lines", "engagement_line", "meta_digest", "online_assistant"]
