"""SPEC 19 everywhere she drives: plans keep to the shield on her keep (Alg. 4 on a still road and among traffic,
online learning's mixes, the guarded choice, the env's assistant), the drivers who do not do what the model
predicts, and what a drive records of it."""
import dataclasses

import pytest
import torch

from torchstack.config import KEEP, load_config
from torchstack.drive.planning import (
    PlanAssistant,
    Plans,
    Turn,
    drive,
    make_plan,
    planner_of,
    simulated_answer,
    start_states,
    traffic_plan,
)
from torchstack.game.layouts import Road
from torchstack.game.scenario import build_tables
from torchstack.worlds import GridWorld


def _config(shield, extra=()):
    config = load_config(None, list(extra))
    return dataclasses.replace(config, plan=dataclasses.replace(config.plan, shield=shield))


@pytest.mark.parametrize("rule", ["paper", "swept"])
def test_a_shielded_plan_never_announces_an_action_after_which_her_keep_is_unsafe(rule):
    """Every type's oracle plan on the paper's road, at every free state: with the shield no announcement puts
    mass on an action outside A_safe (her keep crashes or leaves the keep-viable set); without it some do (the
    measured 5-12 states of SPEC 19 come from such plans)."""
    config = load_config(None, [f"lane_change={rule}"])
    tables = build_tables(config.scenario)
    road = Road(tables)
    safe = road.keep_safe(0)
    free = torch.tensor(start_states(tables))
    unsafe_without = 0
    for k in range(config.scenario.num_types):
        g = tables.driver_reward[k]
        shielded = make_plan(tables, g, k, allowed=road.shield(0), terminal=config.plan.terminal_value)
        plain = make_plan(tables, g, k, terminal=config.plan.terminal_value)
        u, v = shielded.leader_policy[0, free], plain.leader_policy[0, free]
        assert not bool((u * ~safe[free]).gt(0).any()), k
        unsafe_without += int((v * ~safe[free]).gt(0).any(-1).sum())
    assert unsafe_without > 0


def test_among_traffic_each_steps_plan_keeps_to_that_steps_shield():
    """configs/traffic.toml's road: the plan made at every episode step (over every state, and on X_set of a state)
    announces only the shield's actions of its stage 0 (A_safe, or where it is empty the fewest crashes)."""
    config = load_config("configs/traffic.toml")
    tables = build_tables(config.scenario)
    road = Road(tables)
    g, w = tables.driver_reward[2], planner_of("oracle", tables, 2).w
    for step in (0, 3, 7):
        allowed = road.shield(step)[0]
        plan = traffic_plan(road, g, w, 2, step, shield=True)
        assert not bool((plan.leader_policy[0] * ~allowed).gt(0).any()), step
        x = start_states(tables)[11]
        local = traffic_plan(road, g, w, 2, step, at=x, shield=True)
        assert not bool((local.leader_policy[0, x] * ~allowed[x]).gt(0).any())


@pytest.mark.parametrize("extra", [(), ("lane_change=swept",)])
def test_the_asleep_driver_never_crashes_from_a_keep_viable_start_with_the_shield(extra):
    """Her keep at every step, from every free start, under the oracle's plans of two types: with the shield no
    drive from a keep-viable start crashes and no announcement counts on her answer; without it some do. (The
    driver-only baseline announces keep and steers nothing: asleep, she drives into what is ahead.)"""
    crashes, counted = {}, {}
    for shield in ("keep", "none"):
        config = _config(shield, extra)
        world = GridWorld(config)
        t = world.tables
        for k in (1, 4):
            plans = Plans.of(planner_of("oracle", t, k), k, world, config)
            for start in start_states(t):
                ep = drive(world, PlanAssistant(plans), k, start, max_steps=config.step_limit, driver_action="asleep")
                assert ep.driver_actions == [KEEP] * ep.steps
                crashes[shield] = crashes.get(shield, 0) + int(ep.crashed and ep.viable)
                counted[shield] = counted.get(shield, 0) + sum(ep.keep_unsafe)
    assert crashes["keep"] == 0 and counted["keep"] == 0
    assert counted["none"] > 0


def test_among_traffic_the_asleep_driver_does_not_crash_from_a_viable_start():
    """configs/traffic.toml: a new plan every step among the cars; her keep never crashes from a keep-viable start
    under the shield."""
    config = _config("keep", ())
    config = dataclasses.replace(config, scenario=load_config("configs/traffic.toml").scenario)
    world = GridWorld(config)
    t = world.tables
    plans = Plans.of(planner_of("oracle", t, 0), 0, world, config)
    viable = world.road.viable(0)
    starts = [s for s in start_states(t) if bool(viable[s])][::7]
    for start in starts:
        ep = drive(world, PlanAssistant(plans), 0, start, max_steps=config.step_limit, driver_action="asleep")
        assert not ep.crashed and sum(ep.keep_unsafe) == 0, start


class _Fake:
    """An assistant whose view of her is given: her composite B and the model's prediction."""

    def __init__(self, B, predicted, lam=10.0):
        self.B, self.p, self.lam = B, predicted, lam

    def her_answer(self, turn, k, how, generator=None):
        return int((turn.u @ self.B).argmax())

    def her_composite(self, turn, k):
        return self.B

    def predicted(self, turn):
        return self.p

    def lam_of(self, k):
        return self.lam


def test_the_drivers_who_do_not_do_what_the_model_predicts():
    """asleep keeps; random is uniform over her six answers; noisy draws from her response at lam/10 (flatter
    than hers); late answers the previous announcement; worst takes, of the answers the model gives >= 1 %, the
    one her composite values least at the assistant's action."""
    B = torch.zeros(6, 6)
    B[1] = torch.tensor([0.0, 3.0, -1.0, 0.5, -8.0, 0.2])
    B[3] = torch.tensor([5.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    u = torch.nn.functional.one_hot(torch.tensor(1), 6).double()
    before = torch.nn.functional.one_hot(torch.tensor(3), 6).double()
    predicted = torch.tensor([0.2, 0.7, 0.05, 0.045, 0.004, 0.001])
    fake, turn, prev = _Fake(B, predicted), Turn(0, 0, u, 1), Turn(0, 0, before, 3)
    g = torch.Generator().manual_seed(0)
    assert simulated_answer(fake, turn, 0, "asleep") == KEEP
    draws = torch.tensor([simulated_answer(fake, turn, 0, "random", g) for _ in range(3000)])
    assert torch.bincount(draws, minlength=6).min() > 400
    noisy = torch.tensor([simulated_answer(fake, turn, 0, "noisy", g) for _ in range(3000)])
    flat = torch.softmax(B[1], -1)  # her response at lam / 10 = 1; at lam = 10 she answers 1 (accelerate) always
    assert float((noisy != 1).double().mean()) == pytest.approx(1 - float(flat[1]), abs=0.03)
    assert simulated_answer(fake, turn, 0, "argmax") == 1
    assert simulated_answer(fake, turn, 0, "late", g, prev) == 0  # the previous announcement: 3, where 0 is best
    assert simulated_answer(fake, turn, 0, "late", g, None) == 1  # no previous step: the turn's own
    assert simulated_answer(fake, turn, 0, "worst") == 2  # of 0, 1, 2, 3 (>= 1 %): B[1, 2] = -1 the least; not 4
    with pytest.raises(ValueError, match="driver 'drunk'"):
        simulated_answer(fake, turn, 0, "drunk")


def test_online_mixes_stay_inside_the_shield():
    """An online assistant exploring by the information criterion (and by epsilon-mixing) drives type 3 from
    every fifth start: no announcement puts mass on an action outside the shield of its step."""
    from torchstack.config import AdaptConfig, OnlineConfig
    from torchstack.drive.online import OnlineAssistant
    from torchstack.learn.features import true_coefficients
    from torchstack.learn.models import driver_model
    for explore in ("info", "epsilon"):
        config = _config("keep")
        tables = build_tables(config.scenario)
        model = driver_model("residual", tables)
        meta = (true_coefficients(tables)[0], torch.zeros_like(tables.leader_reward))
        a = OnlineAssistant(tables, model, meta, OnlineConfig(explore=explore), AdaptConfig(), config.plan)
        road = Road(tables)
        gen = torch.Generator().manual_seed(1)
        explored = 0
        for start in start_states(tables)[::5]:
            ep = a.drive(2, start, gen)
            explored += sum(ep.explored)
            for x, u in zip(ep.states, ep.announced):
                assert not bool((torch.tensor(u) * ~road.shield(0)[0, x]).gt(1e-15).any()), (explore, x, u)
        assert explored > 0, explore


def test_an_assistant_from_a_checkpoint_keeps_to_the_shield_by_default(tmp_path):
    """load_assistant takes plan.shield from its config (on by default): its announcement is the shielded plan's."""
    from torchstack.assistants import load_assistant
    from torchstack.checkpoint import model_checkpoint, save_atomic
    from torchstack.learn.features import true_coefficients
    from torchstack.learn.models import model_of
    config = load_config(None)
    tables = build_tables(config.scenario)
    model = model_of(config, tables)
    params = (true_coefficients(tables)[2], torch.zeros(tables.num_states, 6, 6))
    save_atomic(model_checkpoint("meta", config, model, params, iteration=0), tmp_path / "m.pt")
    a = load_assistant(str(tmp_path / "m.pt"))
    road = Road(tables)
    assert a.shield and not bool((a.leader_policy * ~road.shield(0)).gt(0).any())
