"""The camera node: captures the true pose at its frame rate and sends noisy observations."""

from __future__ import annotations

import numpy as np

from wiremote.model.kinematics import Pose
from wiremote.nodes.clock import next_slot_ns
from wiremote.nodes.messages import (
    Observation,
)
from wiremote.nodes.node import (
    CameraParams,
    Node,
    SyncParams,
)

__all__ = ["CameraNode"]


class CameraNode(Node):
    """Observes the true pose at `fps`, adds measurement noise, stamps the capture time."""

    name = "camera"

    def __init__(self, params: CameraParams, rng: np.random.Generator, sync: SyncParams, start_ns: int):
        super().__init__(sync, (), start_ns)
        self.params = params
        self.rng = rng
        self.period_ns = int(1e9 / params.fps)
        self._capture_due_ns = start_ns
        self._noise: list[list[float]] = []

    def next_timer_ns(self) -> int:
        """The next capture (own clock, ns): the camera syncs with no one."""
        return self._capture_due_ns

    def capture_due(self, now_ns: int) -> bool:
        """Whether a capture is due at now_ns, so the driver knows to pass the true pose."""
        return now_ns >= self._capture_due_ns

    def handle_timer(self, now_ns: int, true_pose: Pose | None = None) -> None:
        """Capture, if due; `true_pose` is the world's pose now (physics, not network)."""
        if now_ns < self._capture_due_ns or true_pose is None:
            return
        if not self._noise:
            block = self.rng.standard_normal((256, 3))
            block *= (
                self.params.position_noise_mm,
                self.params.position_noise_mm,
                self.params.heading_noise_rad,
            )
            self._noise = block.tolist()
        nx, ny, nt = self._noise.pop()
        x, y, theta = true_pose
        obs = Observation(self._next_seq("observation"), now_ns, now_ns, x + nx, y + ny, theta + nt)
        self._outgoing.append(("controller", obs))
        self._capture_due_ns = next_slot_ns(self._capture_due_ns, self.period_ns, now_ns)
