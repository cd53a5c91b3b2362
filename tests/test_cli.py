"""The commands end to end with tiny budgets: train.py, adapt.py, evaluate.py; bad input; resume."""
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--set", "train.trees_per_type=40", "--set", "adapt.held_out_trees=10", "--set", "train.checkpoint_every=5"]


def run(script, *args, cwd=None, timeout=600):
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, str(ROOT / script), *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def default_sigint():
    """In the child: SIGINT back to its default. A suite started in the background of a shell without
    job control runs with SIGINT ignored, which its children inherit: Ctrl-C could not be tested."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def snapshot(folder):
    out = {}
    for p in sorted(Path(folder).rglob("*")):
        if p.is_file():
            out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny training run shared by the tests of this module."""
    d = tmp_path_factory.mktemp("run")
    r = run("train.py", "--iters", 12, "--ckpt", d / "meta.pt", "--logdir", d / "runs", "--data-dir", d / "data",
            "--no-progress", *TINY)
    assert r.returncode == 0, r.stderr
    return d, r


def test_train_writes_checkpoint_and_tensorboard_scalars(trained):
    d, r = trained
    assert "checkpoint: " in r.stdout and "logs: " in r.stdout
    assert "threads: 1 of " in r.stdout and "(OMP_NUM_THREADS)" in r.stdout  # the suite's children run with it
    ck = torch.load(d / "meta.pt", weights_only=True)
    assert ck["iteration"] == 12 and ck["kind"] == "meta" and ck["config"]["train"]["features_iterations"] == 12
    assert ck["model"] == "residual" and ck["config"]["goal_reward"] == "arrival"  # the defaults of SPEC 11
    assert ck["seed"] == 768432 and ck["package_version"] and ck["utility"].shape == (90, 6, 6)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    run_dir = next((d / "runs").iterdir())
    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ("loss/test", "loss/state_0_0_0", "loss/state_0_2_0", "step_size/alpha_w", "step_size/beta_r",
                "coefficients/c4", "residual/rms"):
        assert tag in tags, (tag, tags)
    assert any(t.startswith("loss/type_") for t in tags)
    losses = [e.value for e in acc.Scalars("loss/test")]
    assert len(losses) == 12
    assert [round(h["loss"], 9) for h in ck["history"]] == [round(v, 9) for v in losses] or \
        all(abs(a["loss"] - b) < 1e-4 for a, b in zip(ck["history"], losses))


def test_threads_default_to_one_and_are_told(monkeypatch):
    """set_threads: --threads where given, else OMP_NUM_THREADS, else 1 (never two threads by default: they
    collapse beside another CPU job, docs/performance.md); the choice is printed."""
    from torchstack.cli import UsageError, set_threads
    before = torch.get_num_threads()
    said = []
    try:
        monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
        assert set_threads(None, said.append) == 1 and torch.get_num_threads() == 1
        monkeypatch.setenv("OMP_NUM_THREADS", "3")
        assert set_threads(None, said.append) == 3 and torch.get_num_threads() == 3
        assert set_threads(2, said.append) == 2 and torch.get_num_threads() == 2
        with pytest.raises(UsageError, match="--threads 0: expected 1 or more"):
            set_threads(0, said.append)
    finally:
        torch.set_num_threads(before)
    assert [s.split(" (")[0].split(" of ")[0] for s in said] == ["threads: 1", "threads: 3", "threads: 2"]
    assert "(OMP_NUM_THREADS)" in said[1] and "(--threads)" in said[2]


def test_data_is_reloaded_not_regenerated(trained, tmp_path):
    d, _ = trained
    r = run("train.py", "--iters", 1, "--ckpt", tmp_path / "m.pt", "--logdir", tmp_path / "runs",
            "--data-dir", d / "data", "--no-progress", *TINY)
    assert r.returncode == 0, r.stderr
    assert "data: reloaded" in r.stdout


@pytest.mark.parametrize("n", [3, *(pytest.param(n, marks=pytest.mark.slow) for n in (1, 2, 4, 5))])  # 5 s each
def test_adapt_every_type(trained, tmp_path, n):
    d, _ = trained
    r = run("adapt.py", "--type", n, "--ckpt", d / "meta.pt", "--data-dir", d / "data", "--out", tmp_path,
            "--iters", 2)
    assert r.returncode == 0, r.stderr
    assert "reached goal: " in r.stdout and "driver's accumulated reward" in r.stdout
    assert "why: the tabular model" not in r.stdout  # that explanation is the tabular model's alone
    assert (tmp_path / f"meta.type{n}.adapted.pt").is_file() and (tmp_path / f"meta.type{n}.trajectory.png").is_file()
    ad = torch.load(tmp_path / f"meta.type{n}.adapted.pt", weights_only=True)
    assert ad["kind"] == "adapted" and ad["driver_type"] == n
    assert ad["plan_kappa"] in (0.0, 0.25, 0.5, 0.75, 1.0)  # adapt.plan_choice = guarded (issue 29)
    assert f"plan: the model {ad['plan_kappa']:g} of the way" in r.stdout
    assert ("plan_utility" in ad) == (ad["plan_kappa"] < 1)


def test_evaluate_writes_results(trained, tmp_path):
    d, _ = trained
    r = run("evaluate.py", "--ckpt", d / "meta.pt", "--data-dir", d / "data", "--out", tmp_path,
            "--types", "3,5", "--set", "adapt.iterations=2", "--sweep")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "results.json").read_text())
    assert {e["scheme"] for e in res["episodes"]} == {"adapted", "meta", "driver-only", "oracle", "scratch",
                                                      "identifiable"}
    assert {e["type"] for e in res["episodes"]} == {3, 5} and res["seed"] == 768432
    for e in res["episodes"]:
        assert len(e["states"]) == e["steps"] + 1 and e["reached"] == (e["states"][-1] == [9, 0, 0])
    assert (tmp_path / "results.md").is_file() and (tmp_path / "fig2b_type5_baselines.png").is_file()
    assert len(res["forced"]) == 2
    assert len(res["sweep"]) == 2 * 6  # types x schemes, one start each
    assert set(res["plan_choice"]) == {"3",
                                       "5"}  # adapt.plan_choice = guarded: the best of 5 as the adapted model sees it
    for c in res["plan_choice"].values():
        v = c["expected"]
        assert len(v) == 5 and c["kappa"] == max(i for i in range(5) if v[i] >= max(v)) / 4
    for w in res["sweep"]:
        assert w["deviations"] == 5 * w["baseline_steps"] and 0 <= w["recovered"] <= w["deviations"]


@pytest.mark.slow  # end to end, among the slowest of the default suite (10 min on a fresh clone today; target 5)
def test_adapt_online_drives_and_keeps_her_profile(trained, tmp_path):
    """adapt.py --online drives her, prints each step (state, both actions, explored, coefficients),
    writes her profile, and the next run starts from it; a profile of another type is refused."""
    d, _ = trained
    prof = tmp_path / "her.pt"
    args = ["--type", 2, "--ckpt", d / "meta.pt", "--data-dir", d / "data", "--out", tmp_path, "--online",
            "--profile", prof]
    r = run("adapt.py", *args, "--drives", 2, "--logdir", tmp_path / "tb")
    assert r.returncode == 0, r.stderr
    assert "drive 1:" in r.stdout and "drive 2:" in r.stdout and "explored" in r.stdout
    assert r.stdout.count("reached goal:") == 2 and "regret" in r.stdout
    assert prof.is_file() and any((tmp_path / "tb").iterdir())
    first = torch.load(prof, weights_only=True)
    assert first["drives"] == 2 and first["driver_type"] == 2 and len(first["rows"]["state"]) > 0
    r = run("adapt.py", *args)
    assert r.returncode == 0, r.stderr
    assert "2 earlier drives" in r.stdout and "drive 3:" in r.stdout
    again = torch.load(prof, weights_only=True)
    assert again["drives"] == 3 and len(again["rows"]["state"]) > len(first["rows"]["state"])
    _bad("adapt.py", ["--type", 3, *args[2:]], "is of driver type 2, not 3", d)
    _bad("adapt.py", ["--type", 2, "--ckpt", d / "meta.pt", "--drives", 2], "a number of drives needs --online", d)
    _bad("adapt.py", [*args, "--set", "online.explore=greedy"], "online.explore", d)


def test_evaluate_drives_in_a_row_with_the_online_scheme(trained, tmp_path):
    d, _ = trained
    r = run("evaluate.py", "--ckpt", d / "meta.pt", "--data-dir", d / "data", "--out", tmp_path, "--types", "3",
            "--schemes", "online,meta", "--drives", 3, "--set", "adapt.iterations=1")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["drives"] == 3 and res["starts"] == "all"
    by = {}
    for e in res["episodes"]:
        by.setdefault(e["scheme"], []).append(e)
    assert set(by) == {"online", "meta", "oracle"}  # the oracle gives each drive's regret
    for scheme, eps in by.items():
        assert [e["drive"] for e in eps] == [1, 2, 3]
        assert [e["start"] for e in eps] == [e["start"] for e in by["oracle"]]  # the same starts
        for e, o in zip(eps, by["oracle"]):
            assert e["regret"] == pytest.approx(o["reward"] - e["reward"], abs=1e-6)
            assert {"reached", "reward", "start"} <= set(e)
    assert all("coefficient_error" in e and len(e["explored"]) == e["steps"] for e in by["online"])
    assert (tmp_path / "drives_regret.png").is_file() and "drives in a row" in (tmp_path / "results.md").read_text()


def test_solver_settings_from_the_command_line(trained, tmp_path):
    """Issue 20: --set solver.KEY=VALUE reaches the leader solver of train.py (recorded in the
    checkpoint's config, so evaluate.py and adapt.py use it too) and can be overridden there."""
    d, _ = trained
    r = run("train.py", "--iters", 2, "--ckpt", tmp_path / "fast.pt", "--logdir", tmp_path / "runs", "--data-dir",
            d / "data", "--no-progress", "--set", "solver.grid=float32", "--set", "solver.tolerance=1e-9", *TINY)
    assert r.returncode == 0, r.stderr
    ck = torch.load(tmp_path / "fast.pt", weights_only=True)
    assert ck["config"]["solver"]["grid"] == "float32" and ck["config"]["solver"]["tolerance"] == 1e-9
    r = run("evaluate.py", "--ckpt", tmp_path / "fast.pt", "--data-dir", d / "data", "--out", tmp_path / "res",
            "--types", "2", "--schemes", "meta", "--no-figures", "--set", "solver.iterations=30")
    assert r.returncode == 0, r.stderr
    _bad("evaluate.py", ["--ckpt", tmp_path / "fast.pt", "--set", "solver.top_k=0"], "solver.top_k", d)


def _bad(script, args, message, folder):
    before = snapshot(folder)
    r = run(script, *args)
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    err = r.stderr.strip()
    assert "\n" not in err and "Traceback" not in err, err
    assert message in err, err
    assert snapshot(folder) == before


def test_bad_inputs_get_one_line_and_exit_2(trained, tmp_path):
    d, _ = trained
    ck = d / "meta.pt"
    data = ["--data-dir", d / "data"]
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(ck.read_bytes()[:500])
    junk = tmp_path / "junk.pt"
    junk.write_bytes(os.urandom(2000))
    pickled = tmp_path / "pickled.pt"  # junk that opens as a pickle of protocol 214: torch warns, she must not see it
    pickled.write_bytes(b"\x80\xd6" + bytes(range(256)) * 4)
    payload = torch.load(ck, weights_only=True)
    torch.save(dict(payload, format_version=99), tmp_path / "v99.pt")
    negative, colour = tmp_path / "negative.json", tmp_path / "colour.json"
    negative.write_text(json.dumps({"lam": -1}))
    colour.write_text(json.dumps({"colour": 1}))
    blocker = tmp_path / "afile"
    blocker.write_text("")
    cases = [
        ("adapt.py", ["--type", 0, "--ckpt", ck, *data], "--type 0: expected a driver type number 1..5"),
        ("adapt.py", ["--type", 6, "--ckpt", ck, *data], "--type 6: expected a driver type number 1..5"),
        ("adapt.py", ["--type", "x", "--ckpt", ck, *data], "--type 'x'"),
        ("adapt.py", ["--type", 3, "--ckpt", d / "missing.pt", *data], "does not exist"),
        ("adapt.py", ["--type", 3, "--ckpt", trunc, *data], "truncated or corrupt"),
        ("evaluate.py", ["--ckpt", junk, *data, "--out", tmp_path / "o"], "not a torchstack checkpoint"),
        ("adapt.py", ["--type", 3, "--ckpt", pickled, *data], "not a torchstack checkpoint"),
        ("adapt.py", ["--type", 3, "--ckpt", tmp_path / "v99.pt", *data], "format version 99"),
        ("adapt.py", ["--type", 3, "--ckpt", ck, "--set", "lam=5", *data], "made for another scenario"),
        ("adapt.py", ["--type", 3, "--ckpt", ck, "--start", "12,0,0", *data], "off the road"),
        ("adapt.py", ["--type", 3, "--ckpt", ck, "--start", "4,1,0", *data], "inside an obstacle"),
        ("evaluate.py", ["--ckpt", ck, "--starts", "3,0,1", *data, "--out", tmp_path / "o"], "inside an obstacle"),
        ("train.py", ["--config", negative, "--ckpt", tmp_path / "x.pt"], "lam: expected lambda > 0"),
        ("train.py", ["--config", colour, "--ckpt", tmp_path / "x.pt"], "unknown key 'colour'"),
        ("train.py", ["--ckpt", blocker / "meta.pt", "--logdir", tmp_path / "r"], "cannot be created"),
        ("evaluate.py", ["--ckpt", ck, *data, "--out", blocker / "out"], "cannot be created"),
        ("train.py", ["--iters", "ten"], "invalid int value"),
        ("train.py", ["--threads", 0, "--ckpt", tmp_path / "x.pt"], "--threads 0: expected 1 or more"),
    ]
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(2) as pool:  # two commands at a time (each mostly starts Python and torch)
        for f in [pool.submit(_bad, script, args, message, d) for script, args, message in cases]:
            f.result()
    assert not (tmp_path / "x.pt").exists() and not (tmp_path / "o").exists()


def _train_cmd(d, ckpt, iters, extra=()):
    return [sys.executable, str(ROOT / "train.py"), "--iters", str(iters), "--ckpt", str(ckpt), "--logdir",
            str(d / "runs"), "--data-dir", str(d / "data"), "--no-progress", *TINY, *extra]


def _wait_for_checkpoint(path, proc, min_iter, timeout=300):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if path.exists():
            try:
                if torch.load(path, weights_only=True)["iteration"] >= min_iter:
                    return
            except Exception:
                pass
        assert proc.poll() is None, "training ended before a checkpoint was written"
        time.sleep(0.2)
    raise AssertionError("no checkpoint in time")


@pytest.mark.slow  # end to end, among the slowest of the default suite (10 min on a fresh clone today; target 5)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_interrupted_and_resumed_run_equals_straight_run(trained, tmp_path, sig):
    d, _ = trained
    iters = 40  # the 35 iterations after the first checkpoint leave the signal time to arrive under load
    straight = tmp_path / "straight.pt"
    r = subprocess.run(_train_cmd(d, straight, iters), capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr
    ckpt = tmp_path / "cut.pt"
    proc = subprocess.Popen(_train_cmd(d, ckpt, iters), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1"), preexec_fn=default_sigint)
    _wait_for_checkpoint(ckpt, proc, 5)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    if sig == signal.SIGINT:
        assert proc.returncode == 130, err
        assert "resume with: python train.py --resume" in err and "Traceback" not in err
    cut = torch.load(ckpt, weights_only=True)
    assert 5 <= cut["iteration"] <= iters
    r = run("train.py", "--resume", ckpt, "--logdir", d / "runs", "--data-dir", d / "data", "--no-progress")
    assert r.returncode == 0, r.stderr
    a, b = torch.load(straight, weights_only=True), torch.load(ckpt, weights_only=True)
    assert b["iteration"] == iters
    assert torch.equal(a["utility"], b["utility"])


def test_non_finite_guard_stops_and_keeps_nothing_bad(trained, tmp_path):
    d, _ = trained
    ck = tmp_path / "nan.pt"
    r = run("train.py", "--iters", 3, "--ckpt", ck, "--logdir", tmp_path / "runs", "--data-dir", d / "data",
            "--no-progress", *TINY, "--set", "train.model=tabular", "--set", "train.init_noise=1e308")
    assert r.returncode == 1
    assert "non-finite at iteration 1" in r.stderr and "Traceback" not in r.stderr
    assert not ck.exists()


def test_guard_keeps_the_last_good_checkpoint(tmp_path):
    torch.set_default_dtype(torch.float64)
    import dataclasses

    from torchstack.config import Config
    from torchstack.game.scenario import build_tables
    from torchstack.training import NonFiniteError, fresh_state, load_or_generate_data, train
    cfg = Config()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, trees_per_type=40, iterations=6,
                                                             checkpoint_every=1),
                              adapt=dataclasses.replace(cfg.adapt, held_out_trees=10))
    tables = build_tables(cfg.scenario)
    records, _, _ = load_or_generate_data(cfg, tables, str(tmp_path / "data"))
    state = fresh_state(cfg, tables)
    path = str(tmp_path / "g.pt")
    state = train(cfg, tables, records, state, path, progress=False, stop_after=3)
    good = torch.load(path, weights_only=True)
    assert good["iteration"] == 3
    w, r = state.params  # the default residual model: (w, r)
    r = r.clone()
    r[0, 0, 0] = float("nan")
    state.params = (w, r)
    with pytest.raises(NonFiniteError, match="iteration 4"):
        train(cfg, tables, records, state, path, progress=False)
    kept = torch.load(path, weights_only=True)
    assert kept["iteration"] == 3 and torch.equal(kept["utility"], good["utility"])


@pytest.mark.slow  # end to end, among the slowest of the default suite (10 min on a fresh clone today; target 5)
def test_same_seed_same_outputs_bit_for_bit(tmp_path):
    """Twice with one seed, the second time with two torch threads (--threads 2): the same bits."""
    outs = []
    for i in range(2):
        d = tmp_path / f"r{i}"
        threads = ["--threads", i + 1]
        r = run("train.py", "--iters", 4, "--ckpt", d / "meta.pt", "--logdir", d / "runs", "--data-dir", d / "data",
                "--no-progress", "--seed", 11, *threads, *TINY)
        assert r.returncode == 0, r.stderr
        assert f"threads: {i + 1} of " in r.stdout and "(--threads)" in r.stdout
        r = run("evaluate.py", "--ckpt", d / "meta.pt", "--data-dir", d / "data", "--out", d / "res", "--types", "2",
                "--schemes", "adapted,meta", "--set", "adapt.iterations=2", "--no-figures", *threads)
        assert r.returncode == 0, r.stderr
        res = json.loads((d / "res" / "results.json").read_text())
        res.pop("checkpoint")
        outs.append((torch.load(d / "meta.pt", weights_only=True), next((d / "data").iterdir()).read_bytes(), res))
    (a, da, ra), (b, db, rb) = outs
    assert torch.equal(a["utility"], b["utility"]) and a["seed"] == 11
    assert da == db
    assert ra == rb and ra["seed"] == 11


@pytest.mark.slow  # the default suite is at its five minutes
def test_evaluate_in_sumo_through_the_registry(trained, tmp_path):
    """evaluate.py --sim sumo: every scheme's drive in SUMO, recorded with the world's columns (mismatch, refused)
    and the same adapted coefficients as on the grid (the world changes where she drives, not what is learned);
    adapt.py --sim sumo --video saves her drive there as a video, and --online learns from her drive there."""
    pytest.importorskip("libsumo", reason="SUMO is an optional extra: pip install -e '.[sumo]'")
    d, _ = trained
    common = ["--ckpt", d / "meta.pt", "--data-dir", d / "data", "--types", "3", "--schemes", "adapted,oracle",
              "--set", "adapt.iterations=2", "--no-figures", "--no-progress"]
    r = run("evaluate.py", *common, "--sim", "sumo", "--out", tmp_path / "sumo")
    assert r.returncode == 0, r.stderr
    g = run("evaluate.py", *common, "--out", tmp_path / "grid")
    assert g.returncode == 0, g.stderr
    sumo, grid = (json.loads((tmp_path / f / "results.json").read_text()) for f in ("sumo", "grid"))
    recs = [x for x in sumo["episodes"] if x["type"] == 3]
    assert {x["scheme"] for x in recs} == {"adapted", "oracle"}
    assert all("refused" in x and "mismatch" in x for x in recs)
    assert sumo["coefficients"] == grid["coefficients"]
    assert "The abstraction in SUMO" in (tmp_path / "sumo" / "results.md").read_text()
    # adapt.py --sim sumo --video: her drive in SUMO as an mp4, a frame per step drawn from SUMO's vehicle positions
    r = run("adapt.py", "--type", 3, "--ckpt", d / "meta.pt", "--data-dir", d / "data", "--set", "adapt.iterations=2",
            "--sim", "sumo", "--video", tmp_path / "vid", "--out", tmp_path / "ad")
    assert r.returncode == 0, r.stderr
    assert "SUMO: " in r.stdout and (tmp_path / "vid" / "meta.type3.sumo.mp4").stat().st_size > 1000
    # adapt.py --sim sumo --online: she is learned from her drive in SUMO as on the grid
    r = run("adapt.py", "--type", 2, "--ckpt", d / "meta.pt", "--data-dir", d / "data", "--sim", "sumo", "--online",
            "--drives", 1, "--out", tmp_path / "on")
    assert r.returncode == 0, r.stderr
    assert "SUMO: " in r.stdout and "coefficients after the drives" in r.stdout
