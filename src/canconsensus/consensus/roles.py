"""Who is who in a run: the roles of the nodes and the one way to name them.

Agent 0 is the leader, agents 1..N the followers; the plant simulator and the logger are
nodes of the network without an agent of their own. A node's name (``leader``,
``follower_2``, ...) keys its results, seeds its fault injector and names it in fault
flags (``--silent follower_2@10+1``).
"""

from __future__ import annotations

from enum import StrEnum

__all__ = ["Role", "agent_of", "node_name", "sending_nodes"]


class Role(StrEnum):
    PLANT = "plant"
    LEADER = "leader"
    FOLLOWER = "follower"
    LOGGER = "logger"
    ATTACKER = "attacker"  # a rogue node (attacks), never part of the control loop


def node_name(role: str, agent: int | None = None) -> str:
    """``follower_{agent}`` for a follower, the role's own name for every other node."""
    if role == Role.FOLLOWER:
        if agent is None:
            raise ValueError("a follower's name needs its agent number")
        return f"{Role.FOLLOWER}_{agent}"
    return str(Role(role))


def sending_nodes(n_agents: int) -> list[str]:
    """Every node whose frames another node acts on: the plant (SYNC, SENSOR), the leader
    and the followers (STATE, REFRESH, CMD); the SecOC key holders. The logger only
    listens."""
    followers = [node_name(Role.FOLLOWER, i) for i in range(1, n_agents)]
    return [str(Role.PLANT), str(Role.LEADER), *followers]


def agent_of(name: str) -> int | None:
    """The agent number a node name carries (leader 0, follower_i i); None for others."""
    if name == Role.LEADER:
        return 0
    prefix = f"{Role.FOLLOWER}_"
    if name.startswith(prefix) and name[len(prefix):].isdigit():
        return int(name[len(prefix):])
    return None
