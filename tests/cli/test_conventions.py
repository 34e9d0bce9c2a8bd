"""Command-line conventions: `--version` from the package metadata, `--print-config --format
json-schema|toml`, and the JSON Schema generated from the config's SCHEMA."""

import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from wiremote.cli.main import main
from wiremote.config.resolution import resolve
from wiremote.config.schema import SCHEMA, default_toml, json_schema

WIREMOTE = [sys.executable, "-m", "wiremote.cli"]
PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"


def test_version_is_pyprojects():
    version = tomllib.loads(PYPROJECT.read_text())["project"]["version"]
    result = subprocess.run([*WIREMOTE, "--version"], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout == f"wiremote {version}\n"


def test_print_config_formats(capsys):
    assert main(["sim", "--print-config", "--format", "toml"]) == 0
    assert capsys.readouterr().out == default_toml(resolve())  # as resolved: reverse links filled in
    assert main(["run", "--print-config", "--format", "json-schema"]) == 0
    assert json.loads(capsys.readouterr().out) == json_schema()


def test_an_unknown_format_is_a_usage_error():
    result = subprocess.run(
        [*WIREMOTE, "sim", "--print-config", "--format", "yaml"], capture_output=True, text=True
    )
    assert (
        result.returncode == 2
        and "invalid choice: 'yaml'" in result.stderr
        and "Traceback" not in result.stderr
    )


def _node(schema: dict, key: str) -> dict:
    for name in key.split("."):
        assert schema["type"] == "object" and schema["additionalProperties"] is False
        schema = schema["properties"][name]
    return schema


def _leaves(schema: dict, prefix: str = "") -> list[str]:
    if schema.get("type") != "object":
        return [prefix[:-1]]
    return [k for name, sub in schema["properties"].items() for k in _leaves(sub, f"{prefix}{name}.")]


def _conforms(value, node: dict) -> bool:
    """The part of JSON Schema the generated schema uses: type, enum, oneOf, bounds, items, lengths."""
    if "oneOf" in node:
        return sum(_conforms(value, sub) for sub in node["oneOf"]) == 1
    if "enum" in node:
        return value in node["enum"]
    kind = node["type"]
    if kind in ("number", "integer"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if kind == "integer" and not float(value).is_integer():
            return False
        return (
            value >= node.get("minimum", -math.inf)
            and value > node.get("exclusiveMinimum", -math.inf)
            and value <= node.get("maximum", math.inf)
        )
    if kind == "array":
        return (
            isinstance(value, list)
            and node.get("minItems", 0) <= len(value) <= node.get("maxItems", math.inf)
            and all(_conforms(v, node["items"]) for v in value)
        )
    return isinstance(value, {"string": str, "boolean": bool}[kind])


def test_the_schema_has_every_key_with_type_default_range_and_meaning():
    schema = json_schema()
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert sorted(_leaves(schema)) == sorted(SCHEMA)
    for key, spec in SCHEMA.items():
        node = _node(schema, key)
        assert node["default"] == spec.default
        assert node["description"].startswith(spec.help)
        assert {"type", "enum", "oneOf"} & set(node), key
    duration = _node(schema, "duration_s")
    assert (duration["type"], duration["exclusiveMinimum"], duration["maximum"]) == ("number", 0, 86400.0)
    assert _node(schema, "seed")["type"] == "integer"
    assert _node(schema, "trajectory.kind")["enum"] == ["line", "circle", "figure8", "polyline", "csv"]


def test_the_default_config_conforms_and_bad_values_do_not():
    schema = json_schema()
    defaults = tomllib.loads(default_toml())
    flat = {}

    def walk(tree, prefix=""):
        for name, value in tree.items():
            if isinstance(value, dict):
                walk(value, f"{prefix}{name}.")
            else:
                flat[f"{prefix}{name}"] = value

    walk(defaults)
    assert sorted(flat) == sorted(SCHEMA)
    assert all(_conforms(value, _node(schema, key)) for key, value in flat.items())
    assert not _conforms(0.0, _node(schema, "duration_s"))
    assert not _conforms(6, _node(schema, "placement.architecture"))
    assert not _conforms([1.0], _node(schema, "robot.wheel_base_mm"))


def test_the_default_config_validates_with_jsonschema():
    jsonschema = pytest.importorskip("jsonschema")
    schema = json_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    assert list(validator.iter_errors(tomllib.loads(default_toml()))) == []
    assert len(list(validator.iter_errors({"duration_s": 86401, "bogus": 1}))) == 2


def test_version_is_answered_before_the_command_lines_modules_are_imported():
    """`wiremote --version` took ~0.44 s, the imports of every command (numpy, the config schema,
    netem); the console script now answers it first (~0.07 s here)."""
    code = (
        "import sys\nfrom wiremote.cli import main\nmain(['--version'])\n"
        "print(sorted(m for m in ('numpy', 'netem', 'wiremote.cli.main') if m in sys.modules))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[1] == "[]"
