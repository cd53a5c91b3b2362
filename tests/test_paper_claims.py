"""SPEC 9: the paper's claims, checked from a fresh training run of the paper's preset,
``configs/paper.toml`` (slow; run in CI).

Claims that reproduce are asserted; claims that do not are strict xfails, so that a change
which makes one reproduce fails here until docs/results.md is updated.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("paper")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, str(ROOT / "train.py"), "--config", str(ROOT / "configs" / "paper.toml"),
                        "--ckpt", str(d / "meta.pt"), "--logdir",
                        str(d / "runs"), "--data-dir", str(d / "data"), "--no-progress"],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, str(ROOT / "evaluate.py"), "--ckpt", str(d / "meta.pt"), "--data-dir",
                        str(d / "data"), "--out", str(d / "res")], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    res = json.loads((d / "res" / "results.json").read_text())
    import torch
    ck = torch.load(d / "meta.pt", weights_only=True)
    return res, ck


def _episode(res, t, scheme):
    [e] = [e for e in res["episodes"] if e["type"] == t and e["scheme"] == scheme]
    return e


def test_meta_learning_loss_decreases(paper_run):
    _, ck = paper_run
    h = [r["loss"] for r in ck["history"]]
    assert len(h) == 1500
    assert sum(h[-100:]) / 100 < 0.5 * sum(h[:100]) / 100


def test_driver_only_type5_does_not_reach_the_goal(paper_run):
    res, _ = paper_run
    e = _episode(res, 5, "driver-only")
    assert e["start"] == [0, 1, 0] and not e["reached"]


def test_meta_utility_does_not_bring_type5_to_the_goal(paper_run):
    res, _ = paper_run
    assert not _episode(res, 5, "meta")["reached"]


def test_oracle_reaches_the_goal_for_the_aggressive_and_type1_drivers(paper_run):
    res, _ = paper_run
    for t in (1, 2, 3):
        assert _episode(res, t, "oracle")["reached"]


@pytest.mark.xfail(strict=True, reason="does not reproduce: docs/results.md, 'Adapted utilities'")
def test_adapted_utilities_bring_every_type_to_the_goal(paper_run):
    res, _ = paper_run
    for t in range(1, 6):
        assert _episode(res, t, "adapted")["reached"], t


@pytest.mark.xfail(strict=True, reason="does not reproduce: the adapted drives never visit the forced states")
def test_forced_deviations_still_reach_the_goal(paper_run):
    res, _ = paper_run
    for f in res["forced"]:
        assert f["forced"]["forced_applied"] and f["forced"]["reached"]


def test_forced_deviation_report_says_when_a_forced_state_was_not_visited(paper_run):
    res, _ = paper_run
    assert len(res["forced"]) == 2
    for f in res["forced"]:
        e = f["forced"]
        visited = [s for s in e["states"]]
        for fa in f["forced_actions"]:
            if fa["state"] not in visited:
                assert any("never applied" in n for n in e["notes"])
