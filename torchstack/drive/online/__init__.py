"""Learning her while she drives (SPEC 12): the online assistant (her rows, the parameters adapted on them,
the plan, across steps and drives) and what each step announces (safe information gathering). The
adaptation itself, her rows' loss and its minimum, is :mod:`torchstack.learn.rows`'s."""
from .assistant import OnlineAssistant, OnlineEpisode, Turn, empty_rows
from .information import candidates, choose, expected_value, information_gain, leader_play, safe, unsafe_outcomes

__all__ = ["OnlineAssistant", "OnlineEpisode", "Turn", "empty_rows", "candidates", "choose", "expected_value",
           "information_gain", "leader_play", "safe", "unsafe_outcomes"]
