"""Test helper: run a command that launches torch.distributed processes, once more if the launch fails.

A launch fails now and then inside the full test suite (once in CI, once in each of two local
full runs: about one launch in 20-30 there), never in 146 launches run on their own; upstream
reports rare gloo set-up failures over loopback ("connectFullMesh ... Connect timeout",
"Connection closed by peer"). The cause is not found yet. A second failure is a real one and
fails the test; a failed first try is reported as a warning naming the workers' error and a
temp file with the launch's whole output, so that it stays visible.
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
