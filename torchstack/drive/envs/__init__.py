"""The environments (SPEC 13, 15): the scenario as a gymnasium environment whose agent is the assistant
(``torchstack/AssistiveDriving-v0``, its vector form and the Stackelberg assistant as its agent), and the
scenario as a highway-env road (``torchstack/Highway-v0``: :mod:`torchstack.drive.envs.highway`, the optional
extra ``.[highway]``, imported only when made). Importing this package registers both ids::

    import gymnasium, torchstack.drive.envs
    env = gymnasium.make("torchstack/AssistiveDriving-v0", config=None, driver_type=3)
"""
import gymnasium

from .assistant import StackelbergAssistant, adaptation_rows
from .assistive import ENV_ID, AssistiveDrivingEnv
from .responses import DRIVERS, RESPONSES, as_config, check_policy, keep_policy, response_table
from .vector import AssistiveDrivingVectorEnv

HIGHWAY_ID = "torchstack/Highway-v0"
TASK_IDS = {"exit": "torchstack/HighwayExit-v0", "merge": "torchstack/HighwayMerge-v0"}
"""highway-env's own tasks with her car and both players' actions (:mod:`torchstack.drive.envs.highway_tasks`)."""

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="torchstack.drive.envs.assistive:AssistiveDrivingEnv",
                       vector_entry_point="torchstack.drive.envs.vector:AssistiveDrivingVectorEnv",
                       disable_env_checker=False)
if HIGHWAY_ID not in gymnasium.registry:
    gymnasium.register(id=HIGHWAY_ID, entry_point="torchstack.drive.envs.highway:TorchstackHighwayEnv")
for _task, _id in TASK_IDS.items():
    if _id not in gymnasium.registry:
        gymnasium.register(id=_id, entry_point=f"torchstack.drive.envs.highway_tasks:{_task.capitalize()}TaskEnv")

__all__ = ["ENV_ID", "HIGHWAY_ID", "TASK_IDS", "AssistiveDrivingEnv", "AssistiveDrivingVectorEnv",
           "StackelbergAssistant", "adaptation_rows", "DRIVERS", "RESPONSES", "as_config", "check_policy",
           "keep_policy", "response_table"]
