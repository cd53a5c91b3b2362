"""The package's commands run in the test's own process, as ``torchstack.cli.run_main`` runs them (no
interpreter to start): shared by the test folders (``tests/`` is on sys.path, tests/conftest.py)."""
import importlib.util
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _cli(capsys, main, argv, prog="drive.py"):
    """A command run in this process as run_main runs it (no interpreter to start): (exit status, stdout, stderr)."""
    from torchstack.cli import run_main
    capsys.readouterr()
    threads = torch.get_num_threads()
    try:
        with pytest.raises(SystemExit) as e:
            run_main(prog, lambda: main(list(map(str, argv))))
    finally:
        torch.set_num_threads(threads)  # a command's --threads: not for the rest of the suite
    out, err = capsys.readouterr()
    return e.value.code, out, err


def _command(name):
    """The ``main`` of the script ``name``.py at the checkout's top."""
    spec = importlib.util.spec_from_file_location(f"{name}_command", ROOT / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main
