"""Evaluation as a package API (torchstack.evaluation): the spec's checks and defaults, the per-driver draws, the
typed records and their summary, the progress bar."""
import pytest
import torch

from torchstack.evaluation import DriveRecord, evaluate, evaluate_checkpoint, evaluation_spec, summary
from torchstack.worlds import make_world

TINY = ["train.trees_per_type=30", "adapt.held_out_trees=5", "adapt.iterations=3"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A meta checkpoint of the default model after 3 iterations on 30 trees per type, and its data folder."""
    from torchstack.runs import run_config, train_checkpoint
    d = tmp_path_factory.mktemp("eval")
    config = run_config(None, TINY, iters=3)
    assert train_checkpoint(config, str(d / "meta.pt"), str(d / "runs"), str(d / "data")) == 0
    return d


def _records(config, d):
    from torchstack.game.scenario import build_tables
    from torchstack.training import load_or_generate_data
    return load_or_generate_data(config, build_tables(config.scenario), str(d / "data"))[0]


def test_a_drivers_adaptation_does_not_depend_on_the_types_beside_her(tiny):
    """Type 3 adapted in an evaluation of types 1 and 3 is type 3 adapted alone, and is what adapt.py gives her
    (the same checkpoint, seed and trees): each driver's trees are drawn from a generator of her own (a defect: they
    were drawn from one generator for all types, so type 3's coefficients moved with the types evaluated before)."""
    from torchstack.cli import load_meta_checkpoint
    from torchstack.evaluation.one_driver import adapted_drive
    from torchstack.game.scenario import state_index
    ck, config = load_meta_checkpoint(str(tiny / "meta.pt"), None, TINY)
    world = make_world("grid", config)
    records = _records(config, tiny)
    both = evaluate(ck, config, world, evaluation_spec(config, world, [0, 2], ["adapted"]), records)
    alone = evaluate(ck, config, world, evaluation_spec(config, world, [2], ["adapted"]), records)
    assert both.coefficients[3]["adapted"] == alone.coefficients[3]["adapted"]
    assert both.coefficients[1]["adapted"] != both.coefficients[3]["adapted"]
    r = adapted_drive(ck, config, world, 2, state_index(config.scenario, (0, 0, 0)), config.scenario.seed, records)
    assert torch.tensor(both.coefficients[3]["adapted"]).tolist() == r.params[0].tolist()


def test_the_default_schemes_are_the_worlds(tiny):
    """Without --schemes a world drives the schemes it has: the grid every scheme of the paper's evaluation,
    highway-env all but identifiable and with its own IDM ego (a defect: `evaluate.py --sim highway --starts all`
    exited 2 because the default schemes were the grid's); a scheme a world does not drive is refused in one line."""
    pytest.importorskip("highway_env")
    from torchstack.cli import UsageError, load_meta_checkpoint
    from torchstack.drive.planning import SCHEMES
    _, config = load_meta_checkpoint(str(tiny / "meta.pt"), None, TINY)
    grid, highway = make_world("grid", config), make_world("highway", config)
    assert evaluation_spec(config, grid).schemes == SCHEMES
    spec = evaluation_spec(config, highway, starts="all")
    assert "identifiable" not in spec.schemes and "idm" in spec.schemes and "adapted" in spec.schemes
    assert len(spec.starts[0]) == 80  # every state off the obstacles but the goal
    with pytest.raises(UsageError, match="identifiable scheme is not driven"):
        evaluation_spec(config, highway, schemes=["identifiable"])
    with pytest.raises(UsageError, match="--sweep"):
        evaluation_spec(config, highway, sweep=True)


def test_an_evaluation_shows_its_progress(tiny, capsys):
    """A progress bar over the drives, as training has (a defect: `evaluate.py --sim highway` printed nothing for
    a minute and more); none with progress off."""
    evaluate_checkpoint(str(tiny / "meta.pt"), overrides=TINY, types=[0], schemes=["meta", "oracle"], starts="all",
                        data_dir=str(tiny / "data"), progress=True)
    err = capsys.readouterr().err
    assert "evaluating in grid" in err and "/160" in err  # 2 schemes x 80 starts
    evaluate_checkpoint(str(tiny / "meta.pt"), overrides=TINY, types=[0], schemes=["meta"], starts="paper",
                        data_dir=str(tiny / "data"))
    assert "evaluating" not in capsys.readouterr().err


def test_records_and_their_summary():
    """A record says its drive as results.json does (its world's and scheme's extras after the drive's own keys);
    the summary counts, averages, and takes each drive's regret against the oracle's from the same start."""
    def rec(scheme, start, reward, reached=True, crashed=False, **extra):
        return DriveRecord(1, list(start), scheme, 0, reached, crashed, 3, reward, [], [], [], False, [], dict(extra))
    records = [rec("oracle", (0, 0, 0), -2.0), rec("oracle", (0, 1, 0), -4.0),
               rec("meta", (0, 0, 0), -3.0), rec("meta", (0, 1, 0), -7.0, reached=False, crashed=True, seconds=1.5)]
    d = records[3].to_dict()
    assert list(d)[:4] == ["type", "start", "scheme", "episode"] and d["seconds"] == 1.5 and records[3].get("seconds")
    rows = {r["scheme"]: r for r in summary(records)}
    assert rows["meta"]["episodes"] == 2 and rows["meta"]["reached"] == 1 and rows["meta"]["crashed"] == 1
    assert rows["meta"]["mean_reward"] == -5.0 and rows["meta"]["mean_regret"] == pytest.approx(2.0)
    assert rows["oracle"]["mean_regret"] == 0.0 and rows["oracle"]["success_rate"] == 1.0
