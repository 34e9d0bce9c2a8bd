"""netem: link impairment models with Linux netem's syntax, and a userspace UDP proxy.

The models (`netem.profile`, `netem.model`, `netem.distributions`, `netem.traces`)
are pure and seeded: they never read a clock or open a socket, so the simulator
and the proxy share them. The proxy (`netem.proxy`) is the asyncio shell;
`netem.capture` measures it as a receiver on the wire does (tcpdump on loopback). This
package imports nothing of wiremote's. Semantics: netem/SEMANTICS.md.
"""

from netem.distributions import empirical_from_samples
from netem.model import LinkModel, LinkStats, Release, SharedServer, Verdict
from netem.profile import (
    FourState,
    GilbertElliott,
    Profile,
    ProfileError,
    Rate,
    Service,
    Slot,
    Trace,
    parse_profile,
    render_profile,
)
from netem.traces import DelaySeries, TraceError, load_delay_series, parse_delay_series

__all__ = [
    "DelaySeries",
    "FourState",
    "GilbertElliott",
    "LinkModel",
    "LinkStats",
    "Profile",
    "ProfileError",
    "Rate",
    "Release",
    "Service",
    "SharedServer",
    "Slot",
    "Trace",
    "TraceError",
    "Verdict",
    "empirical_from_samples",
    "load_delay_series",
    "parse_delay_series",
    "parse_profile",
    "render_profile",
]
