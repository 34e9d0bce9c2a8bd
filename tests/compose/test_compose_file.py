"""docker-compose.yml read as data (no podman needed): the link proxies' control APIs are
bound to their fixed address on the internal network only and need the token secret."""

from __future__ import annotations

import ipaddress
import re
from pathlib import Path

import pytest

from wiremote.cli.main import build_parser

yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[2]
LINKS = {"link-camera-controller": "8474", "link-controller-robot": "8475"}


def _expand(text: str) -> str:
    """Compose's ${NAME:-default} with every variable unset."""
    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", text)


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_no_port_is_published_on_the_host(compose):
    assert all("ports" not in service for service in compose["services"].values())


@pytest.mark.parametrize("name", sorted(LINKS))
def test_a_link_binds_its_control_api_to_its_own_network_address_with_a_token(compose, name):
    service = compose["services"][name]
    argv = [_expand(str(word)) for word in service["command"]]
    args = build_parser().parse_args(argv)  # the `link` command accepts every option given
    fixed = service["networks"]["wiremote"]["ipv4_address"]
    assert str(args.control) == f"{fixed}:{LINKS[name]}"
    network = compose["networks"]["wiremote"]["ipam"]["config"][0]
    assert ipaddress.ip_address(fixed) in ipaddress.ip_network(network["subnet"])
    assert ipaddress.ip_address(fixed) not in ipaddress.ip_network(network["ip_range"])
    assert args.control_token_file == "/run/secrets/wiremote_control_token"
    assert set(service["secrets"]) == {"wiremote_key", "wiremote_control_token"}
    assert "wiremote_control_token" in compose["secrets"]


def test_the_fixed_addresses_differ(compose):
    fixed = [compose["services"][n]["networks"]["wiremote"]["ipv4_address"] for n in LINKS]
    assert len(set(fixed)) == len(fixed)
