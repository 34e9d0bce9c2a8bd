"""How a reverse link left empty is resolved, and the shared-medium key."""

from __future__ import annotations

import tomllib

import pytest

from wiremote.cli.main import main
from wiremote.config.resolution import resolve
from wiremote.config.schema import ConfigError


def test_reverse_copies_the_propagation_never_the_queue():
    c = resolve(
        overrides=['links.controller_robot="service exp 8ms delay 2ms 1ms loss 1% order fifo seed 9"']
    )
    assert c.link("robot_controller") == "delay 2ms 1ms loss random 1% order fifo"
    c = resolve(overrides=['links.controller_robot="service exp 8ms"'])
    assert c.link("robot_controller") == ""  # no propagation: an ideal reverse


def test_reverse_copies_a_plain_forward_profile_unchanged():
    c = resolve(overrides=['links.camera_controller="delay 20ms 5ms distribution normal"'])
    assert c.link("controller_camera") == "delay 20ms 5ms distribution normal"
    assert resolve().link("robot_controller") == "delay 3ms 1ms order fifo"


def test_a_reverse_given_is_kept_and_a_queue_there_is_the_users_choice():
    c = resolve(
        overrides=[
            'links.controller_robot="service exp 8ms"',
            'links.robot_controller="rate 1mbit delay 1ms"',
        ]
    )
    assert c.link("robot_controller") == "rate 1mbit delay 1ms"


def test_a_reverse_given_alone_gives_the_forward_its_propagation():
    c = resolve(overrides=['links.robot_controller="delay 9ms rate 1mbit"'])
    assert c.link("controller_robot") == "delay 9ms"
    assert c.link("robot_controller") == "delay 9ms rate 1mbit"


def test_a_shared_medium_copies_the_service_too():
    c = resolve(
        overrides=[
            'links.controller_robot="service exp 4ms delay 1ms"',
            "links.controller_robot_medium=shared",
        ]
    )
    assert c.link("robot_controller") == "delay 1ms service exp 4ms"
    assert c["links.controller_robot_medium"] == "shared"
    assert resolve()["links.controller_robot_medium"] == "duplex"


def test_a_shared_medium_needs_a_service_on_both_directions():
    with pytest.raises(
        ConfigError, match="links.controller_robot_medium: expected a service on links.controller_robot"
    ):
        resolve(overrides=["links.controller_robot_medium=shared"])
    with pytest.raises(ConfigError, match="expected a service on links.robot_controller"):
        resolve(
            overrides=[
                'links.controller_robot="service exp 4ms"',
                'links.robot_controller="delay 1ms"',
                "links.controller_robot_medium=shared",
            ]
        )
    with pytest.raises(ConfigError, match="links.controller_robot_medium: expected one of duplex, shared"):
        resolve(overrides=["links.controller_robot_medium=half"])


def test_print_config_shows_the_reverse_links_as_resolved(capsys):
    assert main(["sim", "--print-config", "--set", "links.controller_robot=service exp 8ms delay 2ms"]) == 0
    links = tomllib.loads(capsys.readouterr().out)["links"]
    assert links["controller_robot"] == "service exp 8ms delay 2ms"
    assert links["robot_controller"] == "delay 2ms"
    assert links["controller_camera"] == "delay 133ms"


def test_print_config_with_a_bad_value_is_one_line_and_status_2(capsys):
    assert main(["sim", "--print-config", "--set", "links.controller_robot_medium=half"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("wiremote: config: links.controller_robot_medium: expected")
