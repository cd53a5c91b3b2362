"""Test helper: run a command that launches torch.distributed processes, once more if the launch fails.

Gloo's connection set-up over loopback fails now and then on a loaded machine (upstream reports
"connectFullMesh ... Connect timeout" and "Connection closed by peer"; here about once in a few
hundred launches, in CI and once locally). A second failure is a real one and fails the test; a
failed first try is reported as a warning with the workers' error, so it stays visible.
"""
import os
import subprocess
import tempfile
import warnings

from torchstack.distributed import root_cause


def run_launch(cmd, **kw) -> subprocess.CompletedProcess:
    """``subprocess.run(cmd, capture_output=True, text=True, **kw)``, tried a second time if it fails."""
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if r.returncode != 0:
        fd, path = tempfile.mkstemp(prefix="torchstack-launch-", suffix=".log")
        with os.fdopen(fd, "w") as f:
            f.write(r.stderr)
        warnings.warn(f"a torch.distributed launch failed and is tried again: {root_cause(r.stderr)} "
                      f"(its output: {path})")
        r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    return r
