"""Test helper: run a command that launches torch.distributed processes, once more if the launch fails.

Gloo's connection set-up over loopback fails now and then on a loaded machine (upstream reports
"connectFullMesh ... Connect timeout" and "Connection closed by peer"; here about once in a few
hundred launches, in CI and once locally). A second failure is a real one and fails the test; a
failed first try is reported as a warning with the workers' error, so it stays visible.
"""
import re
import subprocess
import warnings


def root_cause(stderr: str) -> str:
    """The last ``SomethingError: ...`` line of a launch's output (else its last line)."""
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if re.match(r"^[\w.]*(Error|Exception)\b", ln)]
    return (errors or lines or ["?"])[-1]


def run_launch(cmd, **kw) -> subprocess.CompletedProcess:
    """``subprocess.run(cmd, capture_output=True, text=True, **kw)``, tried a second time if it fails."""
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if r.returncode != 0:
        warnings.warn(f"a torch.distributed launch failed and is tried again: {root_cause(r.stderr)}")
        r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    return r
