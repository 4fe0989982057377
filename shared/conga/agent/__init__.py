"""One robot's agent without I/O: the pose filter, the tracking law, the stale-input rules and
the emergency-stop latch (:class:`~conga.agent.core.AgentCore`), used by the robot_agent service
and by every in-process fleet runner."""

from conga.agent.config import AgentConfig, AgentConfigError
from conga.agent.core import AgentCore

__all__ = ["AgentConfig", "AgentConfigError", "AgentCore"]
