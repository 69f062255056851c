"""``ros2 run isps_ros gym_sim --ros-args -p env_id:=InvertedPendulum-v5``: any Gymnasium environment as a simulator node.

Runs episodes of ``gymnasium.make(env_id)`` under the policies the learner publishes
and returns them as trials of testbed ``gym:<env_id>`` over the same protocol
(``docs/protocol.md``, "Gymnasium testbeds"); everything else is
:mod:`sim_nodes.simulator_node` (parameters ``name``, ``seed``, ``episode_delay``,
``incarnation``).  Without a distro: ``python -m sim_nodes.gym_sim --ros-args -p env_id:=...``.

Parameters (besides the common ones)
------------------------------------
env_id : str
    A registered Gymnasium id, e.g. ``Pendulum-v1``, ``CartPole-v1``, ``InvertedPendulum-v5``.
gym_horizon, gym_policy, gym_obs_scale, gym_pool_low, gym_pool_high
    :class:`isps_ros.testbeds.gym.GymOptions`: give the same values as the learner's.

The node name is ``gym_sim`` (the default sender in the trial ids); start several with
``-r __node:=gym_sim_2`` and distinct seeds.
"""
import sys

from isps_ros import node_glue
from isps_ros.run_config import options_of
from isps_ros.testbeds.gym import PREFIX, GymOptions
from sim_nodes.simulator_node import SimulatorNode, StartupError
from sim_nodes.simulator_node import main as _main

NODE_NAME = "gym_sim"


class GymSimulatorNode(SimulatorNode):
    """A simulator node of testbed ``gym:<env_id>`` (``env_id`` and the gym_* options are parameters)."""

    NODE_NAME = NODE_NAME

    def __init__(self, testbed: str = "gym", **kwargs):
        super().__init__(testbed, node_name=NODE_NAME, **kwargs)

    def _testbed(self, testbed: str) -> tuple[str, dict]:
        node_glue.declare_option(self, "env_id", "", "Gymnasium environment id, e.g. InvertedPendulum-v5 "
                                 "(the testbed is gym:<env_id>)", read_only=True)
        options = {}
        for opt in options_of(GymOptions):
            node_glue.declare_option(self, opt.name, opt.default, opt.doc, read_only=True, item=opt.item)
            options[opt.name] = self.get_parameter(opt.name).value
        env_id = self.get_parameter("env_id").value
        if not isinstance(env_id, str) or not env_id:
            raise StartupError("parameter env_id is required, e.g. -p env_id:=InvertedPendulum-v5")
        from isps_ros.run_config import coerce

        try:
            options = {o.name: coerce(o, options[o.name]) for o in options_of(GymOptions)}
        except ValueError as exc:
            raise StartupError(str(exc)) from None
        return PREFIX + env_id, options


def main(args=None) -> int:
    """Run the Gymnasium simulator until Ctrl-C / SIGTERM."""
    return _main("gym", args, node_class=GymSimulatorNode)


if __name__ == "__main__":
    sys.exit(main())
