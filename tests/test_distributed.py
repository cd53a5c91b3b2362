"""Issue 14: meta-training on torch.distributed (gloo, 2 CPU processes) equals one process, bit for bit."""
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from launch import run_launch  # noqa: E402  (tests/ is on sys.path)
from test_cli import _wait_for_checkpoint, default_sigint, run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--set", "train.trees_per_type=40", "--set", "adapt.held_out_trees=10", "--no-progress"]


def torchrun(*args, nproc=2, timeout=600, script="train.py", **popen):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
           str(ROOT / script), *map(str, args)]
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    if popen:
        return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                preexec_fn=default_sigint)
    return run_launch(cmd, env=env, timeout=timeout)


def _generated_scenario(path):
    """A small scenario unlike the paper's: 3 types, a 2-lane road of 7, horizon 3."""
    path.write_text(json.dumps({
        "positions": 7, "lanes": 2, "velocities": 3, "obstacles": [[3, 1]], "goal": [6, 0, 0], "horizon": 3,
        "sigma": [1, 1, 0], "type_probs": [0.5, 0.3, 0.2],
        "driver_types": [{"c1": [0.5, 0.1], "c2": [0.5, 0.6, 1.5]}, {"c1": [1.2, 0.0], "c2": [1.0, 1.0, 1.5]},
                         {"c1": [0.4, 0.2], "c2": [0.6, 0.4, 2.0], "c4": 1.0}]}))
    return ["--config", path]


@pytest.mark.parametrize("case", [pytest.param("paper-tabular", marks=pytest.mark.slow), "paper-features",
                                  pytest.param("generated-tabular", marks=pytest.mark.slow)])
def test_two_processes_give_the_same_meta_model_as_one(tmp_path, case):
    extra = list(SMALL)
    if case.endswith("features"):
        extra += ["--set", "train.model=features"]
    if case.startswith("generated"):
        extra += _generated_scenario(tmp_path / "small.json")
    data = ["--data-dir", tmp_path / "data"]
    one = run("train.py", "--iters", 3, "--ckpt", tmp_path / "one.pt", "--logdir", tmp_path / "r1", *data, *extra)
    assert one.returncode == 0, one.stderr
    two = torchrun("--iters", 3, "--ckpt", tmp_path / "two.pt", "--logdir", tmp_path / "r2", *data, *extra)
    assert two.returncode == 0, two.stderr
    assert two.stdout.count("checkpoint: ") == 1  # only rank 0 prints
    a, b = torch.load(tmp_path / "one.pt", weights_only=True), torch.load(tmp_path / "two.pt", weights_only=True)
    assert a["world_size"] == 1 and b["world_size"] == 2 and b["iteration"] == 3
    assert torch.equal(a["utility"], b["utility"])
    if case.endswith("features"):
        assert torch.equal(a["coefficients"], b["coefficients"])
    assert len(list((tmp_path / "r2").iterdir())) == 1  # one TensorBoard run, from rank 0


@pytest.mark.slow  # end to end, among the slowest of the default suite (10 min on a fresh clone today; target 5)
def test_distributed_resume_equals_a_straight_single_process_run(tmp_path):
    data = ["--data-dir", tmp_path / "data"]
    straight = run("train.py", "--iters", 6, "--ckpt", tmp_path / "s.pt", "--logdir", tmp_path / "r", *data, *SMALL)
    assert straight.returncode == 0, straight.stderr
    first = torchrun("--iters", 3, "--ckpt", tmp_path / "d.pt", "--logdir", tmp_path / "r", *data, *SMALL)
    assert first.returncode == 0, first.stderr
    resumed = torchrun("--resume", tmp_path / "d.pt", "--iters", 6, "--logdir", tmp_path / "r", *data, "--no-progress")
    assert resumed.returncode == 0, resumed.stderr
    a, b = torch.load(tmp_path / "s.pt", weights_only=True), torch.load(tmp_path / "d.pt", weights_only=True)
    assert b["iteration"] == 6 and torch.equal(a["utility"], b["utility"])


@pytest.mark.slow  # end to end, among the slowest of the default suite (10 min on a fresh clone today; target 5)
@pytest.mark.parametrize("script", ["evaluate.py", "adapt.py"])
def test_adaptation_and_planning_under_torchrun_equal_one_process(tmp_path, script):
    """evaluate.py / adapt.py with 2 processes: the same adaptation, plans and drives as one."""
    data = ["--data-dir", tmp_path / "data"]
    r = run("train.py", "--iters", 2, "--ckpt", tmp_path / "m.pt", "--logdir", tmp_path / "r", *data, *SMALL,
            "--set", "train.model=features")
    assert r.returncode == 0, r.stderr
    if script == "evaluate.py":
        args = ["--ckpt", tmp_path / "m.pt", *data, "--types", "4", "--schemes", "adapted,meta,oracle,scratch",
                "--set", "adapt.iterations=2", "--no-figures"]
        one, two = run(script, *args, "--out", tmp_path / "one"), torchrun(*args, "--out", tmp_path / "two",
                                                                          script=script)
        assert one.returncode == 0 and two.returncode == 0, (one.stderr, two.stderr)
        a, b = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("one", "two"))
        assert a["episodes"] == b["episodes"] and a["summary"] == b["summary"]
        assert a["coefficients"] == b["coefficients"]
    else:
        args = ["--type", 3, "--ckpt", tmp_path / "m.pt", *data, "--iters", 2]
        one, two = run(script, *args, "--out", tmp_path / "one"), torchrun(*args, "--out", tmp_path / "two",
                                                                          script=script)
        assert one.returncode == 0 and two.returncode == 0, (one.stderr, two.stderr)
        assert two.stdout.count("reached goal: ") == 1
        assert one.stdout.splitlines()[-4:-2] == two.stdout.splitlines()[-4:-2]
        a, b = (torch.load(tmp_path / d / "m.type3.adapted.pt", weights_only=True) for d in ("one", "two"))
        assert torch.equal(a["coefficients"], b["coefficients"])


@pytest.mark.parametrize("mistake", [["--iters", "0"], pytest.param(["--no-such-option"], marks=pytest.mark.slow)])
def test_a_user_mistake_under_torchrun_prints_its_line_once(mistake):
    """Issue 20: every process meets the same mistake; rank 0 alone prints its one line."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(ROOT / "train.py"), *mistake]
    r = subprocess.run(cmd, env=dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1"),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode != 0
    assert r.stderr.count("train.py: error: ") == 1, r.stderr


def _workers(launcher_pid):
    out = subprocess.run(["pgrep", "-P", str(launcher_pid)], capture_output=True, text=True).stdout.split()
    return [int(p) for p in out]


@pytest.mark.slow
@pytest.mark.parametrize("how", ["ctrl-c", "a process dies"])
def test_interrupt_and_a_dying_process(tmp_path, how):
    """Ctrl-C: every process stops after the same iteration, rank 0 saves and says how to resume.
    A killed process: the others end with one line and the last checkpoint stays whole."""
    ck = tmp_path / "m.pt"
    proc = torchrun("--iters", 400, "--ckpt", ck, "--logdir", tmp_path / "r", "--data-dir", tmp_path / "data",
                    *SMALL, "--set", "train.checkpoint_every=5", popen=True)
    _wait_for_checkpoint(ck, proc, 5)
    if how == "ctrl-c":
        proc.send_signal(signal.SIGINT)
    else:
        os.kill(max(_workers(proc.pid)), signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode != 0
    cut = torch.load(ck, weights_only=True)  # whole, not half-written
    assert cut["world_size"] == 2 and 5 <= cut["iteration"] < 400
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]
    if how == "ctrl-c":
        assert f"interrupted after iteration {cut['iteration']}; checkpoint saved" in err
        assert "resume with: torchrun --nproc_per_node=2 train.py --resume" in err
    else:
        assert "lost the others after iteration" in err and "a process died?" in err
