"""PLC links: deliver grasp targets to the robot PLC with a handshake."""

from drivers.plc.base import DeliveryEvent, GraspTarget, PlcLink, PlcLinkStats, open_plc_link, registry

__all__ = ["DeliveryEvent", "GraspTarget", "PlcLink", "PlcLinkStats", "open_plc_link", "registry"]
