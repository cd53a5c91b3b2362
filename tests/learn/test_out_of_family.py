"""The out-of-family driver benchmark (issue 17, item 4; docs/drivers.md).

The utility files and configs are written by ``experiments/make_out_of_family.py``; these tests
check that the committed files are what the script makes now, that every driver is out of the
structured family g_w (SPEC 10) while the same fitter recovers in-family utilities exactly, and
that each driver's term changes how she drives. The configs are read with tomllib only (loading
``utility = FILE`` drivers through torchstack.config is tested with that support).
"""
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import tomllib
import torch

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "configs"
sys.path.insert(0, str(ROOT / "experiments"))

import make_out_of_family as mof  # noqa: E402

from torchstack.game.scenario import coefficient_vector, utility_from_coefficients, utility_table  # noqa: E402

SCENARIOS = {"paper": (mof.paper_scenario, "out_of_family.toml", 5),
             "four_lanes": (mof.four_lanes_scenario, "four_lanes_out_of_family.toml", 3)}

IN_FAMILY_TOL = 1e-6
"""What the fitter leaves of an in-family utility (measured: below 1e-8 for every type)."""
OUT_ABS = 0.1
"""A driver's within-row fit residual (RMS) must exceed this: at lambda = 10 a utility error of 0.1
moves the quantal response's logits by 1, i.e. changes her choice probabilities by up to a factor e
(measured: 0.33-0.68, five orders of magnitude above IN_FAMILY_TOL)."""
OUT_FRACTION = 0.5
"""... and be at least this fraction of the RMS of her term itself (within-row centred): more than
half of what the term adds is outside the family (measured: 0.78-1.0)."""
DIFFER_FRACTION = 0.1
"""Her best response to a keep-everywhere leader differs from her base type's in at least this share
of the driving states (measured: 9/80-37/131, i.e. 11-28%)."""


@pytest.fixture(scope="module", params=list(SCENARIOS))
def bench(request):
    make, config_file, minimum = SCENARIOS[request.param]
    config = make()
    return dict(name=request.param, config=config, drivers=mof.make_drivers(config), fitter=mof.FamilyFitter(config),
                config_file=config_file, minimum=minimum)


def test_committed_files_are_what_the_script_makes(bench):
    assert len(bench["drivers"]) >= bench["minimum"]
    for d in bench["drivers"]:
        path = CONFIGS / mof.OUT_DIR / d.file
        assert path.is_file(), f"{path} missing: run python experiments/make_out_of_family.py"
        stored = np.load(path)
        assert stored.dtype == np.float64
        assert np.abs(stored - d.utility.numpy()).max() <= 1e-12, d.file


def test_files_have_the_scenario_shape_and_finite_values(bench):
    S = bench["config"].num_states
    for d in bench["drivers"]:
        stored = np.load(CONFIGS / mof.OUT_DIR / d.file)
        assert stored.shape == (S, 6, 6)
        assert np.isfinite(stored).all()


def test_config_entries_point_at_the_files(bench):
    with open(CONFIGS / bench["config_file"], "rb") as f:
        raw = tomllib.load(f)
    assert raw["goal_reward"] == "arrival"
    types = raw["driver_types"]
    assert len(types) == len(bench["drivers"]) >= bench["minimum"]
    assert len(raw["type_probs"]) == len(types)
    assert math.isclose(sum(raw["type_probs"]), 1.0, abs_tol=1e-9)
    assert max(raw["type_probs"]) - min(raw["type_probs"]) < 1e-9  # uniform
    for entry, d in zip(types, bench["drivers"]):
        assert set(entry) == {"name", "utility", "start"}
        assert entry["name"] == d.name
        assert (CONFIGS / entry["utility"]).is_file()  # relative to the config's folder
        assert Path(entry["utility"]).name == d.file
        assert tuple(entry["start"]) == d.start == mof.base_start(bench["config"], d.base)
    assert raw["crash_cost"] == "paper"  # SPEC 3's costs, under which the drivers were made (SPEC 14)
    if bench["name"] == "paper":  # every other scenario key at its default
        assert set(raw) == {"goal_reward", "crash_cost", "type_probs", "driver_types"}
    else:  # the scenario keys of configs/four_lanes.toml
        with open(CONFIGS / "four_lanes.toml", "rb") as f:
            base = tomllib.load(f)
        keys = set(base) - {"driver_types", "type_probs"}
        assert set(raw) == keys | {"driver_types", "type_probs", "crash_cost"}
        assert all(raw[k] == base[k] for k in keys)


def test_paper_starts_are_the_papers():
    config = mof.paper_scenario()
    assert [mof.base_start(config, k) for k in range(5)] == [(0, 0, 0), (0, 1, 0), (0, 0, 0), (0, 1, 0), (0, 1, 0)]


def test_fitter_recovers_in_family_utilities(bench):
    """The base types' own utilities, and a few other in-family w (c21, c22 off the search grid),
    are fitted to ~0: a fitter that missed the family's best w would fail here."""
    config, fitter = bench["config"], bench["fitter"]
    for t in config.driver_types:
        fit = fitter.fit(utility_table(config, t.costs))
        assert fit.residual_rms < IN_FAMILY_TOL, t.name
        assert fit.target_rms > 1.0
    for w in ([0.9, 0.3, 0.37, 0.83, 2.2, 0.4], [0.2, 0.0, 0.61, 0.29, 0.7, 1.7]):
        g = utility_from_coefficients(fitter.terms, torch.tensor(w, dtype=torch.float64), 10.0, config.obstacles)
        assert fitter.fit(g).residual_rms < IN_FAMILY_TOL, w


def test_drivers_are_out_of_family(bench):
    config, fitter = bench["config"], bench["fitter"]
    for d in bench["drivers"]:
        fit = fitter.fit(d.utility)
        term = mof._centre(d.utility - utility_table(config, config.driver_types[d.base].costs))[fitter.rows]
        term_rms = float(term.pow(2).mean().sqrt())
        assert fit.residual_rms > OUT_ABS, d.name
        assert fit.residual_rms > OUT_FRACTION * term_rms, d.name
        # the fit is no worse than her base type's coefficients (the fitter's answer is a real optimum)
        base_w = coefficient_vector(config.driver_types[d.base].costs)
        at_base = mof._centre(utility_from_coefficients(fitter.terms, base_w, 10.0, config.obstacles))[fitter.rows]
        y = mof._centre(d.utility)[fitter.rows]
        assert fit.residual_rms <= float((y - at_base).pow(2).mean().sqrt()) + 1e-12


def test_terms_change_driving_and_keep_it_sensible(bench):
    config = bench["config"]
    live = mof.driving_states(config)
    obstacle = ~mof.Road.of(config).live[:, 0, 0]
    for d in bench["drivers"]:
        base = utility_table(config, config.driver_types[d.base].costs)
        assert torch.equal(d.utility[obstacle], base[obstacle])  # the term is zero at crash cells
        differ = (mof.best_response(config, d.utility) != mof.best_response(config, base)) & live
        assert int(differ.sum()) >= DIFFER_FRACTION * int(live.sum()), d.name
        # in full control of the car, her own utility still takes her to the goal from her start
        reach = mof.own_control_reach(config, d.utility)
        assert bool(reach[mof.state_index(config, d.start)]), d.name
