"""Test helper: run a command that launches torch.distributed processes, once.

Until issue 20 a failed launch was tried a second time: about one launch in 20-30 failed inside
the full suite (rank 1 ending with "terminate called without an active exception", SIGABRT, at
exit). The processes now meet at a barrier before the process group is destroyed and end with
``os._exit`` (``torchstack.cli.run_main``); 100 consecutive launches with the default suite
beside them had no failure (``benchmarks/launch_check.py``, docs/performance.md), so a failure is
a real one. Its whole output is kept in a temp file named in a warning, next to the workers' error.
"""
import os
import subprocess
import tempfile
import warnings

from torchstack.game.distributed import root_cause


def run_launch(cmd, **kw) -> subprocess.CompletedProcess:
    """``subprocess.run(cmd, capture_output=True, text=True, **kw)``; a failed launch's output is kept."""
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if r.returncode != 0:
        fd, path = tempfile.mkstemp(prefix="torchstack-launch-", suffix=".log")
        with os.fdopen(fd, "w") as f:
            f.write(r.stderr)
        warnings.warn(f"a torch.distributed launch failed: {root_cause(r.stderr)} (its output: {path})")
    return r
