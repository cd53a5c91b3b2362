"""A person drives (SPEC 16, issue 28): drive.py with scripted keys, the recording of her rows, going on
with it, adaptation from recorded drives, one-line errors for bad files, the window under Xvfb."""
import dataclasses
import hashlib
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from commands import _cli, _command  # tests/ is on sys.path (tests/conftest.py)

from torchstack.config import ACTIONS, Config
from torchstack.game.scenario import build_tables, state_index
from torchstack.learn.features import true_coefficients
from torchstack.learn.models import model_of

ROOT = Path(__file__).resolve().parents[2]
KEYS = "# her drive\naccelerate\naccelerate\n\nleft   # around the obstacle\nkeep\n"
KEYED = [ACTIONS.index(a) for a in ("accelerate", "accelerate", "left", "keep")]
NO_PYGAME = ("import runpy, sys; sys.modules['pygame'] = None; sys.argv = sys.argv[1:]; "
             "runpy.run_path(sys.argv[0], run_name='__main__')")


def run(script, *args, env=None, block_pygame=False):
    env = dict(os.environ if env is None else env, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    pre = ["-c", NO_PYGAME] if block_pygame else []
    return subprocess.run([sys.executable, *pre, str(ROOT / script), *map(str, args)], env=env, capture_output=True,
                          text=True, timeout=300)


def sha(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def drive_main():
    return _command("drive")


@pytest.fixture(scope="module")
def adapt_main():
    return _command("adapt")


@pytest.fixture(scope="module")
def setting():
    """The default config (residual model) and a meta checkpoint of it, made without training: type 1's
    coefficients and r = 0 (what a drive does is the same for any meta model)."""
    from torchstack.checkpoint import model_checkpoint, save_atomic
    config = Config()
    tables = build_tables(config.scenario)
    model = model_of(config, tables)
    params = (true_coefficients(tables)[0], torch.zeros(tables.num_states, 6, 6))
    return config, tables, model, params, (model_checkpoint, save_atomic)


@pytest.fixture(scope="module")
def meta(setting, tmp_path_factory):
    config, _, model, params, (model_checkpoint, save_atomic) = setting
    path = tmp_path_factory.mktemp("meta") / "meta.pt"
    save_atomic(model_checkpoint("meta", config, model, params, iteration=0), path)
    return path


@pytest.fixture(scope="module")
def first_drive(meta, tmp_path_factory):
    """drive.py --keys, headless and without pygame: her first recorded drive."""
    d = tmp_path_factory.mktemp("drive")
    (d / "her.keys").write_text(KEYS)
    r = run("drive.py", "--ckpt", meta, "--keys", d / "her.keys", "--record", d / "her.drives.pt", "--headless",
            block_pygame=True)
    assert r.returncode == 0, r.stderr
    return d, r


def test_scripted_drive_records_the_rows_the_keys_dictate(first_drive, setting):
    """Her actions in the recording are the keys; each row's next state is SPEC 2's step of the assistant's
    action and hers; the printed drive equals the recording read back; the package runs without pygame."""
    from torchstack.checkpoint import load_recording
    d, r = first_drive
    _, tables, *_ = setting
    rec = load_recording(str(d / "her.drives.pt"), tables)
    rows = rec.rows
    assert rows["action"].tolist() == KEYED and rows["drive"].tolist() == [1] * 4
    assert rows["step"].tolist() == [0, 1, 2, 3]
    assert torch.equal(rows["next_state"], tables.next_state[rows["state"], rows["assistant"], rows["action"]])
    assert rows["state"][0] == state_index(tables.config, (0, 0, 0)) and torch.equal(rows["state"][1:],
                                                                                     rows["next_state"][:-1])
    assert torch.equal(rows["assistant"], rows["leader"].argmax(1))  # the assistant plays its announcement's argmax
    assert not bool(rows["timed_out"].any()) and rows["coefficients"].shape == (4, 6)
    plain = ~rows["explored"]  # an announcement that does not explore is its plan's, at her state
    assert torch.equal(rec.policies[rows["plan"], 0, rows["state"]][plain], rows["leader"][plain])
    dr = rec.drives[0]
    assert dr["outcome"] == "script" and dr["steps"] == 4 and dr["twin"] is None and dr["start"] == [0, 0, 0]
    assert dr["obstacles"] == [list(o) for o in tables.config.obstacles] and dr["traffic"] == []
    from torchstack.game.scenario import action_name, state_of
    printed = [line.split() for line in r.stdout.splitlines() if line[:4].strip().isdigit() and "[" in line][:4]
    for i, cols in enumerate(printed):  # step, p, y, v, assistant, her action, explored, c11..c4
        x = int(rows["state"][i])
        assert cols[0] == str(i) and " ".join(cols[1:4]) == str(list(state_of(tables.config, x)))
        assert cols[4] == action_name(int(rows["assistant"][i])) and cols[5] == action_name(KEYED[i])
        assert [float(c) for c in cols[7:13]] == pytest.approx(rows["coefficients"][i].tolist(), abs=0.006)
    assert "ended: script" in r.stdout and "recording: " in r.stdout
    assert "coefficients (hers, adapted; meta)" in r.stdout


def test_a_second_drive_continues_the_recording(capsys, drive_main, first_drive, meta, tmp_path):
    """Her next drive with the same file: drive 2, the rows of drive 1 kept bit for bit, her learning going on
    from them (the file's parameters are where drive 2's adaptation left them)."""
    d, _ = first_drive
    path = tmp_path / "her.drives.pt"
    shutil.copy(d / "her.drives.pt", path)
    first = torch.load(path, weights_only=True)
    (tmp_path / "more.keys").write_text("keep\nright\n")
    code, out, err = _cli(capsys, drive_main, ["--ckpt", meta, "--keys", tmp_path / "more.keys", "--record", path,
                                               "--headless"])
    assert code == 0, err
    assert out.startswith("threads: ") and out.splitlines()[1].startswith("drive 2 of this driver")
    now = torch.load(path, weights_only=True)
    assert [dr["drive"] for dr in now["drives"]] == [1, 2] and now["drives"][1]["steps"] == 2
    for k, v in first["rows"].items():
        assert torch.equal(now["rows"][k][:4], v), k
    assert now["rows"]["drive"].tolist() == [1] * 4 + [2, 2] and now["rows"]["action"][4:].tolist() == [0, 4]
    assert torch.equal(now["policies"][:first["policies"].shape[0]], first["policies"])
    assert now["rows"]["coefficients"][-1].tolist() == pytest.approx(now["params"][0].tolist(), abs=1e-12)


def test_a_recording_read_back_goes_on_as_the_same_session(setting, tmp_path):
    """Drive 1 recorded and read back equals the drive (every column); drive 2 from the file read back
    equals drive 2 in the session that recorded drive 1 (same announcements, same coefficients)."""
    from torchstack.checkpoint import load_recording, save_recording
    from torchstack.drive.pilot.person import PersonDrive, params_digest
    from torchstack.drive.pilot.recording import Recording
    from torchstack.drive.pilot.session import online_assistant
    config, tables, model, params, _ = setting
    ck = {"model": model.kind, "params": params}
    start = state_index(config.scenario, (0, 1, 0))

    def one(assistant, keys, rec=None):
        drive = PersonDrive(assistant, start, max_steps=len(keys))
        if rec is not None:
            rec.begin(start, "meta.pt", params_digest(model.kind, params), model.kind)
        for b in keys:
            row = drive.answer(b)
            if rec is not None:
                rec.add(row, assistant.theta)
        drive.finish()
        if rec is not None:
            rec.end(drive.outcome, assistant.theta)
        return drive.episode

    a, rec = online_assistant(config, ck, tables, model=model), Recording(tables)
    ep1 = one(a, [1, 3, 0], rec)
    save_recording(tmp_path / "r.pt", rec)
    back = load_recording(str(tmp_path / "r.pt"), tables)
    for k, v in rec.rows.items():
        assert torch.equal(back.rows[k], v), k
    assert back.drives == rec.drives and torch.equal(back.policies, rec.policies)
    assert back.rows["state"].tolist() == ep1.states[:-1] and back.rows["next_state"].tolist() == ep1.states[1:]
    assert back.rows["leader"].tolist() == ep1.announced and back.rows["action"].tolist() == ep1.driver_actions
    assert back.rows["assistant"].tolist() == ep1.leader_actions
    assert back.rows["coefficients"].tolist() == ep1.coefficients
    ep2a = one(a, [0, 4])
    b = online_assistant(config, ck, tables, back.assistant_state(), model=model)
    assert b.drives == 1 and len(b.rows) == 3
    ep2b = one(b, [0, 4])
    assert ep2a.states == ep2b.states and ep2a.leader_actions == ep2b.leader_actions
    for u, v in zip(ep2a.announced + ep2a.coefficients, ep2b.announced + ep2b.coefficients):
        assert u == pytest.approx(v, abs=1e-9)


def test_adaptation_from_recorded_drives_of_a_twin_moves_w_toward_hers(capsys, adapt_main, setting, meta, tmp_path):
    """Two drives of type 3's simulated twin, recorded through the same code, then adapt.py --drives FILE
    (no trees, no --type needed; --type 3 for the report): c11 and the coefficient error move toward hers."""
    from torchstack.checkpoint import save_recording
    from torchstack.drive.pilot.person import PersonDrive, params_digest
    from torchstack.drive.pilot.recording import Recording
    from torchstack.drive.pilot.session import online_assistant
    from torchstack.drive.planning.starts import start_of
    from torchstack.learn.features import effective_coefficients
    config, tables, model, params, _ = setting
    # the drives recorded without SPEC 19's shield on her keep: the shield keeps some of the assistant's mixes from
    # being announced (two near the road's edge here), and two drives then move c11 by 0.099 instead of 0.18
    config = dataclasses.replace(config, plan=dataclasses.replace(config.plan, shield="none"))
    a, rec = online_assistant(config, {"model": model.kind, "params": params}, tables, model=model), Recording(tables)
    start = state_index(config.scenario, start_of(config.scenario, 2))
    for _ in range(2):
        drive = PersonDrive(a, start, twin=2)
        rec.begin(start, str(meta), params_digest(model.kind, params), model.kind, twin=2)
        while not drive.over:
            rec.add(drive.answer(drive.twin_answer()), a.theta)
        drive.finish()
        rec.end(drive.outcome, a.theta)
        assert drive.outcome == "goal"
    save_recording(tmp_path / "twin.drives.pt", rec)
    code, out, err = _cli(capsys, adapt_main, ["--ckpt", meta, "--drives", tmp_path / "twin.drives.pt", "--out",
                                               tmp_path, "--type", 3], "adapt.py")
    assert code == 0, err
    assert "her twin (type 3)" in out and "true 1.5" in out
    ad = torch.load(tmp_path / "meta.twin.drives.adapted.pt", weights_only=True)
    assert ad["kind"] == "adapted" and ad["driver_type"] == 3 and ad["drives"].endswith("twin.drives.pt")
    true = true_coefficients(tables)[2]
    w, w_meta = ad["coefficients"], params[0]
    err = lambda v: float((effective_coefficients(v) - effective_coefficients(true)).norm())  # noqa: E731
    assert abs(float(w[0]) - 1.5) < abs(float(w_meta[0]) - 1.5) - 0.1, w
    assert err(w) < err(w_meta) - 0.05, (err(w), err(w_meta))
    code, out, err = _cli(capsys, adapt_main, ["--ckpt", meta, "--drives", tmp_path / "twin.drives.pt", "--out",
                                               tmp_path / "person"], "adapt.py")
    assert code == 0, err
    assert "(meta " in out and "true" not in out.split("\n", 1)[1]  # a person: no --type, no true ones


@pytest.mark.parametrize("text, says", [("keep\nleft\nfaster\n", "line 3: 'faster' is not an action"),
                                        ("# nothing\n\n", "holds no action"), (None, "does not exist")])
def test_bad_key_files_give_one_line(capsys, drive_main, meta, tmp_path, text, says):
    keys = tmp_path / "bad.keys"
    if text is not None:
        keys.write_text(text)
    code, _, err = _cli(capsys, drive_main, ["--ckpt", str(meta), "--keys", str(keys), "--record",
                                             str(tmp_path / "r.pt")])
    assert code == 2 and err.count("\n") == 1 and err.startswith("drive.py: error: ") and says in err, err
    assert not (tmp_path / "r.pt").exists()


def _foreign(meta, tmp_path, first_drive, setting):
    """Files that are not a usable recording, each with what the error says."""
    from torchstack.checkpoint import save_atomic
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"PK\x03\x04 not a torch file at all")
    cut = tmp_path / "cut.pt"
    cut.write_bytes((first_drive[0] / "her.drives.pt").read_bytes()[:300])
    good = torch.load(first_drive[0] / "her.drives.pt", weights_only=True)
    other = tmp_path / "other.pt"
    save_atomic({**good, "scenario": {**good["scenario"], "positions": 12}}, other)
    broken = tmp_path / "broken.pt"
    save_atomic({**good, "rows": {**good["rows"], "action": good["rows"]["action"][:2]}}, broken)
    version = tmp_path / "v9.pt"
    save_atomic({**good, "format_version": 9}, version)
    return [(junk, "truncated or corrupt"), (cut, "truncated or corrupt"), (Path(meta),
                                                                            "not a torchstack drive recording"),
            (other, "another scenario"), (broken, "is broken"), (version, "format version 9")]


def test_bad_or_foreign_recordings_give_one_line_and_stay_untouched(capsys, drive_main, adapt_main, meta, tmp_path,
                                                                     first_drive, setting):
    (tmp_path / "k.keys").write_text("keep\n")
    for path, says in _foreign(meta, tmp_path, first_drive, setting):
        before = sha(path)
        code, _, err = _cli(capsys, drive_main, ["--ckpt", str(meta), "--keys", str(tmp_path / "k.keys"), "--headless",
                                              "--record", str(path)])
        assert code == 2 and err.count("\n") == 1 and says in err, (path.name, err)
        assert sha(path) == before, path.name
    other_meta = tmp_path / "other_meta.pt"  # her learning goes on only from the meta model it began with
    config, tables, model, params, (model_checkpoint, save_atomic) = setting
    save_atomic(model_checkpoint("meta", config, model, (true_coefficients(tables)[1], params[1])), other_meta)
    good = first_drive[0] / "her.drives.pt"
    before = sha(good)
    code, _, err = _cli(capsys, drive_main, ["--ckpt", other_meta, "--keys", tmp_path / "k.keys", "--headless",
                                             "--record", good])
    assert code == 2 and err.count("\n") == 1 and "another meta checkpoint" in err and sha(good) == before, err
    code, _, err = _cli(capsys, adapt_main, ["--ckpt", meta, "--drives", tmp_path / "broken.pt", "--out", tmp_path],
                        "adapt.py")
    assert code == 2 and err.count("\n") == 1 and err.startswith("adapt.py: error: ") and "is broken" in err, err
    assert not list(tmp_path.glob("*.adapted.pt"))


def test_a_file_that_is_no_torchstack_file_is_named_so_without_the_internal_exception(capsys, drive_main, adapt_main,
                                                                                      meta, tmp_path, first_drive):
    """A text file (or any file torch.save did not write) given as a recording, a checkpoint or a profile: the one
    line says what it is not, and a cut file that it is truncated or corrupt, with no exception text of torch's
    or pickle's in parentheses (it said "truncated or corrupt (pop from empty list)")."""
    notes = tmp_path / "notes.txt"
    notes.write_text("0 1 2\nher drives, typed by hand\n")
    words = tmp_path / "words.txt"
    words.write_text("hello\n")
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    cut = tmp_path / "cut.pt"
    cut.write_bytes((first_drive[0] / "her.drives.pt").read_bytes()[:300])
    keys = tmp_path / "k.keys"
    keys.write_text("keep\n")
    for path, says in ((notes, "is not a torchstack drive recording"), (words, "is not a torchstack drive recording"),
                       (empty, "is empty"), (cut, "is truncated or corrupt")):
        code, _, err = _cli(capsys, adapt_main, ["--ckpt", meta, "--drives", path, "--out", tmp_path], "adapt.py")
        assert code == 2 and err == f"adapt.py: error: recording {str(path)!r} {says}\n", err
    code, _, err = _cli(capsys, adapt_main, ["--ckpt", notes, "--drives", first_drive[0] / "her.drives.pt", "--out",
                                             tmp_path], "adapt.py")
    assert code == 2 and err == f"adapt.py: error: checkpoint {str(notes)!r} is not a torchstack checkpoint\n", err
    code, _, err = _cli(capsys, drive_main, ["--ckpt", meta, "--keys", keys, "--headless", "--profile", words])
    assert code == 2 and err == f"drive.py: error: profile {str(words)!r} is not a torchstack profile\n", err
    # a recording of the right format whose insides are broken: what is wrong, not Python's exception
    from torchstack.checkpoint import save_atomic
    good = torch.load(first_drive[0] / "her.drives.pt", weights_only=True)
    no_plans, drives_a_number = tmp_path / "no_plans.pt", tmp_path / "drives_a_number.pt"
    save_atomic({k: v for k, v in good.items() if k != "policies"}, no_plans)
    save_atomic({**good, "drives": 3}, drives_a_number)
    for path, says in ((no_plans, "is broken: it has no 'policies' field"),
                       (drives_a_number, "is broken: a field does not hold what a drive recording holds")):
        code, _, err = _cli(capsys, adapt_main, ["--ckpt", meta, "--drives", path, "--out", tmp_path], "adapt.py")
        assert code == 2 and err == f"adapt.py: error: recording {str(path)!r} {says}\n", err
    assert not list(tmp_path.glob("*.adapted.pt"))


def test_without_a_display_or_pygame_it_says_so_in_one_line(capsys, drive_main, meta, monkeypatch):
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER"):
        monkeypatch.delenv(name, raising=False)
    code, _, err = _cli(capsys, drive_main, ["--ckpt", str(meta)])
    assert code == 2 and err.count("\n") == 1 and "no display" in err and "--keys" in err, err
    monkeypatch.setitem(sys.modules, "pygame", None)  # as if pygame were not installed
    code, _, err = _cli(capsys, drive_main, ["--ckpt", str(meta)])
    assert code == 2 and err.count("\n") == 1 and "pygame is not installed" in err, err
    code, _, err = _cli(capsys, drive_main, ["--ckpt", str(meta), "--headless"])
    assert code == 2 and "--headless needs --keys" in err


def test_a_frame_renders_without_a_display(setting, tmp_path):
    """The window's picture on a Surface, no display: her car, the goal and an obstacle where they belong."""
    pygame = pytest.importorskip("pygame")
    from torchstack.drive.pilot.window import CAR, GOAL, OBSTACLE, Frame, _cell, render
    config, tables, *_ = setting
    sc = config.scenario
    frame = Frame(sc, 1, 0, 15, [state_index(sc, (0, 1, 0))], [0, 1, 0, 0, 0, 0], 1)
    surface = render(frame)
    pygame.image.save(surface, str(tmp_path / "frame.png"))
    assert (tmp_path / "frame.png").stat().st_size > 1000
    cell = _cell(sc)
    x0, y0 = (surface.get_width() - sc.positions * cell) // 2, 56

    def at(p, y, dx=0.5, dy=0.5):
        return tuple(surface.get_at((int(x0 + (p + dx) * cell), int(y0 + (sc.lanes - 1 - y + dy) * cell))))[:3]
    assert at(0, 1, 0.3, 0.2) == CAR and at(9, 0, 0.1, 0.1) == GOAL and at(3, 0) == OBSTACLE


def test_a_crash_is_shown_where_she_crashed_and_into_what(setting, tmp_path):
    """The window's end screen draws a red cross over the cell she crashed into and says into what (a defect: a crash
    was never shown); a simulator's own picture of her car is drawn below the grid."""
    pytest.importorskip("pygame")
    import numpy as np

    from torchstack.drive.pilot import window
    from torchstack.drive.pilot.window import BAD, Frame, _cell, frame_size, render
    config, *_ = setting
    sc = config.scenario
    shown = []
    draw_text = window._text
    window._text = lambda pygame, surface, text, *a, **k: shown.append(text) or draw_text(pygame, surface, text, *a,
                                                                                          **k)
    try:
        trail = [state_index(sc, (0, 0, 1)), state_index(sc, (1, 0, 2)), state_index(sc, (3, 0, 0))]
        frame = Frame(sc, 1, 2, 15, trail, outcome="crash", crash=((3, 0), "an obstacle"))
        surface = render(frame)
    finally:
        window._text = draw_text
    assert any("crashed into an obstacle at [3, 0]" in t for t in shown), shown
    cell = _cell(sc)
    x0, y0 = (surface.get_width() - sc.positions * cell) // 2, 56
    centre = (int(x0 + 3.5 * cell), int(y0 + (sc.lanes - 1 + 0.5) * cell))
    assert tuple(surface.get_at(centre))[:3] == BAD  # the cross's centre, over the obstacle's cell
    picture = np.zeros((60, 300, 3), dtype=np.uint8)
    picture[..., 1] = 200  # a green picture
    big = render(Frame(sc, 1, 0, 15, [state_index(sc, (0, 1, 0))], [1, 0, 0, 0, 0, 0], 0, picture=picture))
    assert big.get_size() == frame_size(sc, True) and big.get_height() > surface.get_height()
    below = y0 + sc.lanes * cell + 34
    greens = [tuple(big.get_at((big.get_width() // 2, y)))[:3] for y in range(below, below + 200)]
    assert (0, 200, 0) in greens


def test_the_figures_show_where_a_drive_crashed(tmp_path, monkeypatch):
    """The trajectory figure and the drive strip mark the crash cell and say into what (a defect: they did not)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchstack import plots
    from torchstack.config import ScenarioConfig
    from torchstack.drive.render import CRASH, draw_crash
    sc = ScenarioConfig()
    fig, ax = plt.subplots()
    draw_crash(ax, ((3, 0), "an obstacle"))
    assert [line.get_label() for line in ax.get_lines()] == [CRASH]
    assert [t.get_text() for t in ax.texts] == ["crashed into an obstacle"]
    plt.close(fig)
    drawn = []
    monkeypatch.setattr(plots, "draw_crash", lambda ax, crash: drawn.append(crash))
    states = [state_index(sc, (0, 0, 1)), state_index(sc, (1, 0, 2)), state_index(sc, (3, 0, 0))]
    plots.save_trajectory_figure(str(tmp_path / "t.png"), sc, [states, states[:2]], ["a", "b"],
                                 [((3, 0), "an obstacle"), None])
    plots.save_drive_strip(str(tmp_path / "s.png"), sc, states, "c", crash=((3, 0), "a vehicle"))
    assert drawn == [((3, 0), "an obstacle"), None, ((3, 0), "a vehicle")]


def test_what_she_reads_cites_no_spec(setting, monkeypatch, capsys, first_drive):
    """A participant has no SPEC: the window's texts (driving, exploring, under the guard, after a step, at the end
    of each outcome), the key legend, drive.py's prints of a drive and its --help say it in plain words."""
    pytest.importorskip("pygame")
    from torchstack.drive.pilot import window
    from torchstack.drive.pilot.keys import legend
    config, *_ = setting
    sc = config.scenario
    trail = [state_index(sc, (0, 1, 0)), state_index(sc, (1, 1, 1))]
    shown = []
    draw_text = window._text
    monkeypatch.setattr(window, "_text", lambda pygame, surface, text, *a, **k: shown.append(text)
                        or draw_text(pygame, surface, text, *a, **k))
    w = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    frames = [window.Frame(sc, 1, 1, 15, trail, [0.6, 0.4, 0, 0, 0, 0], 0, explored=True, last=(0, 1, False),
                           coefficients=w, meta=w, true=w, step_time=2.0),
              window.Frame(sc, 1, 1, 15, trail, [0, 1, 0, 0, 0, 0], 1, fallback=True, last=(1, 0, True))]
    frames += [window.Frame(sc, 2, 1, 15, trail, last=(0, 0, False), outcome=o, coefficients=w, meta=w)
               for o in window.OUTCOMES]
    for f in frames:
        window.render(f)
    assert len(shown) > 40 and "Your move" in " ".join(shown)
    said = shown + legend() + list(window.OUTCOMES.values())
    assert not [t for t in said if "SPEC" in t], [t for t in said if "SPEC" in t]
    _, r = first_drive
    assert "SPEC" not in r.stdout + r.stderr, r.stdout
    import importlib.util
    spec = importlib.util.spec_from_file_location("drive_help", ROOT / "drive.py")
    drive = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(drive)
    with pytest.raises(SystemExit):
        drive.parse_args(["--help"])
    assert "SPEC" not in capsys.readouterr().out


@pytest.fixture
def xvfb():
    """A virtual X display for the window test (started here, stopped after)."""
    exe = shutil.which("Xvfb")
    if exe is None:
        pytest.skip("no Xvfb: the window test needs a virtual X display (Debian/Ubuntu: apt-get install xvfb)")
    pytest.importorskip("pygame", reason="the window needs pygame-ce (pip install -e '.[highway]')")
    display = f":{90 + os.getpid() % 800}"
    proc = subprocess.Popen([exe, display, "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lock = Path(f"/tmp/.X11-unix/X{display[1:]}")
    for _ in range(100):
        if lock.exists() or proc.poll() is not None:
            break
        time.sleep(0.05)
    if proc.poll() is not None:
        pytest.skip(f"no Xvfb: it did not start on {display}")
    yield display
    proc.terminate()
    proc.wait(timeout=10)


def test_a_scripted_drive_in_a_window_under_xvfb(xvfb, meta, tmp_path):
    """The window opens on the virtual display; the keys are played through it; the rows are the keys."""
    (tmp_path / "k.keys").write_text("accelerate\nleft\nright\n")
    env = {k: v for k, v in os.environ.items() if k != "SDL_VIDEODRIVER"}
    env["DISPLAY"] = xvfb
    r = run("drive.py", "--ckpt", meta, "--keys", tmp_path / "k.keys", "--record", tmp_path / "w.pt",
            "--step-time", 0.05, env=env)
    assert r.returncode == 0, r.stderr
    assert "window: " in r.stdout
    rec = torch.load(tmp_path / "w.pt", weights_only=True)
    assert rec["rows"]["action"].tolist() == [1, 3, 4] and rec["drives"][0]["outcome"] in ("script", "goal")


def test_her_keys_in_the_window_under_xvfb(xvfb, setting, monkeypatch):
    """The window's keys: an arrow is its action, an unbound key is ignored, no key is keep after the step
    time, Esc ends the drive; a key pressed before the frame was shown does not count."""
    monkeypatch.setenv("DISPLAY", xvfb)
    monkeypatch.delenv("SDL_VIDEODRIVER", raising=False)
    from torchstack.config import ACCEL, KEEP, LEFT, STOP
    from torchstack.drive.pilot.window import Frame, Window
    config, tables, *_ = setting
    sc = config.scenario
    window = Window(sc)
    pygame = window.pygame
    try:
        def press(*keys):
            for k in keys:
                pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=k, mod=0, unicode="", scancode=0))
        frame = Frame(sc, 1, 0, 15, [state_index(sc, (0, 0, 0))], [1, 0, 0, 0, 0, 0], 0)
        press(pygame.K_LEFT)
        window.show(frame)  # pressed before she saw it: dropped
        assert window.wait_key(0.05) == ("timeout", KEEP)
        press(pygame.K_a, pygame.K_UP)
        assert window.wait_key(2) == ("key", ACCEL)
        press(pygame.K_LEFT)
        assert window.wait_key(2) == ("key", LEFT)
        press(pygame.K_s)
        assert window.wait_key(2) == ("key", STOP)
        press(pygame.K_ESCAPE)
        assert window.wait_key(2) == ("quit", None)
        assert window.screen.get_size() == (960, 56 + 3 * 64 + 34 + 310)
        # a real-time step (drive.py --realtime): her last key before the period ends, keep if none
        t0 = time.monotonic()
        press(pygame.K_UP, pygame.K_a, pygame.K_LEFT)
        assert window.latest_key(t0 + 0.3) == ("key", LEFT) and time.monotonic() >= t0 + 0.3
        assert window.latest_key(time.monotonic() + 0.05) == ("timeout", KEEP)
        press(pygame.K_UP, pygame.K_ESCAPE)
        assert window.latest_key(time.monotonic() + 5) == ("quit", None)
    finally:
        window.close()


@pytest.mark.slow  # two drive.py runs in highway-env among its IDM cars (about 12 s)
def test_drive_py_among_highway_envs_cars_drives_and_refuses_to_record(meta, tmp_path):
    """drive.py --sim highway among highway-env's own cars: her keys drive, learned on each step's abstraction of
    the cars; --record there is refused in one line and writes nothing (a recording does not keep the cars)."""
    pytest.importorskip("torchstack.drive.envs.highway", reason="highway-env is an optional extra")
    (tmp_path / "k.keys").write_text(KEYS)
    among = ("drive.py", "--ckpt", meta, "--sim", "highway", "--set", "highway.traffic=idm", "--keys",
             tmp_path / "k.keys",
             "--headless")
    r = run(*among, "--record", tmp_path / "cars.pt")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "among highway-env's cars" in r.stderr, r.stderr
    assert not (tmp_path / "cars.pt").exists()
    r = run(*among)
    assert r.returncode == 0 and "steps differ from the game's prediction" in r.stdout, r.stderr


def test_a_scripted_drive_in_highway_env_records_where_highway_env_took_the_car(meta, tmp_path):
    """drive.py --sim highway: the keys are her actions, each row's next state is highway-env's, which is the
    game's prediction under the swept rule wherever that predicts no crash, and the drive says how many
    steps differed."""
    pytest.importorskip("torchstack.drive.envs.highway", reason="highway-env is an optional extra")
    from torchstack.checkpoint import load_recording
    from torchstack.worlds.highway import HighwayWorld
    (tmp_path / "k.keys").write_text(KEYS)
    r = run("drive.py", "--ckpt", meta, "--sim", "highway", "--keys", tmp_path / "k.keys", "--record",
            tmp_path / "h.pt", "--headless")
    assert r.returncode == 0, r.stderr
    tables = HighwayWorld(Config()).tables
    rows = load_recording(str(tmp_path / "h.pt"), tables).rows
    n = len(rows["action"])
    assert rows["action"].tolist() == KEYED[:n] and n > 0
    predicted = tables.next_state[rows["state"], rows["assistant"], rows["action"]]
    safe = torch.tensor([int(x) not in tables.crash_states for x in predicted])
    assert torch.equal(rows["next_state"][safe], predicted[safe])
    assert f"highway-env: {int((rows['next_state'] != predicted).sum())} of {n} steps differ" in r.stdout
