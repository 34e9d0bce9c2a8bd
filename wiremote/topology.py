"""Who talks to whom: the three nodes, the links between them, their reverse directions, the proxy
that carries each pair of directions and the seed each proxy draws from.

The one place these facts are written; the simulator, the services, the run reader, the soak
schedule and the figures all import them from here.
"""

from __future__ import annotations

__all__ = [
    "DISPLAY_ORDER",
    "ENDPOINTS",
    "FORWARD_LINKS",
    "FORWARD_OF",
    "LINKS",
    "LINK_OF",
    "NODES",
    "PROXY_OF",
    "REVERSE_OF",
    "WIRELESS_LINK",
    "proxy_seed",
]

NODES: tuple[str, ...] = ("camera", "controller", "robot")

# Every link is one direction. The forward links carry the control path (camera → controller →
# robot); each has a reverse that carries the replies (clock sync, the robot's status).
FORWARD_LINKS: tuple[str, ...] = ("camera_controller", "controller_robot")
REVERSE_OF: dict[str, str] = {
    "camera_controller": "controller_camera",
    "controller_robot": "robot_controller",
}
FORWARD_OF: dict[str, str] = {reverse: forward for forward, reverse in REVERSE_OF.items()}
LINKS: tuple[str, ...] = ("camera_controller", "controller_camera", "controller_robot", "robot_controller")

# The wireless link under study, whose stage stream the send strategies drive.
WIRELESS_LINK = "controller_robot"

# Which link a datagram from node A to node B crosses.
LINK_OF: dict[tuple[str, str], str] = {
    ("camera", "controller"): "camera_controller",
    ("controller", "camera"): "controller_camera",
    ("controller", "robot"): "controller_robot",
    ("robot", "controller"): "robot_controller",
}
ENDPOINTS: dict[str, tuple[str, str]] = {link: pair for pair, link in LINK_OF.items()}

# One proxy per forward link carries both of its directions (upstream: the forward link).
PROXY_OF: dict[str, str] = {forward: f"proxy_{forward}" for forward in FORWARD_LINKS}
_PROXY_SEED_OFFSET = {"camera_controller": 1, "controller_robot": 2}


def proxy_seed(run_seed: int, forward_link: str) -> int:
    """The seed of a forward link's proxy in a real-time run: distinct per link, fixed by the run's seed."""
    return run_seed * 2 + _PROXY_SEED_OFFSET[forward_link]


# Links in the order a report shows them: the wireless link and its reverse first.
DISPLAY_ORDER: tuple[str, ...] = (WIRELESS_LINK, REVERSE_OF[WIRELESS_LINK]) + tuple(
    link for link in LINKS if link not in (WIRELESS_LINK, REVERSE_OF[WIRELESS_LINK])
)
