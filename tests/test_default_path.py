"""SPEC 11, issue 17: the default path assists. A full default training run (`python train.py`, no
option), then `adapt.py --type N` for every type of the paper: each reaches the goal from her
paper start (slow; run in CI)."""
import pytest
import torch
from test_cli import run  # noqa: E402  (tests/ is on sys.path)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("default")
    r = run("train.py", "--ckpt", d / "meta.pt", "--logdir", d / "runs", "--data-dir", d / "data", "--no-progress")
    assert r.returncode == 0, r.stderr
    return d


def test_the_default_checkpoint_is_the_assisting_setting(default_run):
    ck = torch.load(default_run / "meta.pt", weights_only=True)
    assert ck["model"] == "residual" and ck["config"]["goal_reward"] == "arrival"
    assert ck["iteration"] == ck["config"]["train"]["features_iterations"] == 300


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_adapt_brings_every_type_to_the_goal_from_her_paper_start(default_run, tmp_path, n):
    r = run("adapt.py", "--type", n, "--ckpt", default_run / "meta.pt", "--data-dir", default_run / "data", "--out",
            tmp_path)
    assert r.returncode == 0, r.stderr
    assert "reached goal: yes" in r.stdout, r.stdout
