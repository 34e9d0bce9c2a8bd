"""Fuzzing the `wiremote` command line's config and profile parsing, end to end.

`wiremote sim --duration 0.5` is driven in-process with random `--set KEY=VALUE` overrides
(known and unknown keys; values huge, tiny, NaN, inf, non-ASCII, with newlines and NULs, netem
profiles built from netem's own words) and a small random --config file. Its contract: either a
clean run (exit 0, one valid JSON object on stdout — never NaN — and its run directory written)
or one stderr line and exit 2; never a traceback, never another exception.

Derandomized by the suite's `ci` profile (tests/conftest.py); `make fuzz` runs the random,
longer `fuzz` profile. A bug found here is pinned as an @example.
"""

from __future__ import annotations

import contextlib
import io
import json
import tempfile
from pathlib import Path

import tomli_w
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from wiremote.cli.main import main
from wiremote.config.schema import SCHEMA, _toml_value, unflatten

FUZZ = settings(
    max_examples=max(150, settings.default.max_examples // 20),  # each clean example is a run
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
SIM = ["sim", "--duration", "0.5", "--set", "warmup_s=0.1", "--json"]

NETEM_WORDS = [
    "delay", "loss", "rate", "limit", "order", "fifo", "duplicate", "corrupt", "reorder", "slot",
    "distribution", "normal", "pareto", "gemodel", "state", "service", "exp", "trace", "bytes",
    "packets", "ms", "us", "s", "%", "kbit", "mbit", "bit", "0", "1", "5ms", "1e300ms", "nan",
    "inf", "-1", "100%", "1e-300", "10ms", "3", "2mbit", "99999999999999",
]  # fmt: skip

numbers = st.one_of(
    st.integers(min_value=-(2**80), max_value=2**80).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(
        ["nan", "inf", "-inf", "1e308", "1e-308", "1e400", "-0.0", "0x1f", "1_000", "１２", "١٢"]
    ),
)
texts = st.text(
    alphabet=st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=24
)  # newlines, NULs, non-ASCII
profiles = st.lists(st.sampled_from(NETEM_WORDS), max_size=8).map(" ".join)
literals = st.one_of(
    st.lists(st.floats(allow_nan=True, allow_infinity=True).map(repr), max_size=4).map(
        lambda xs: "[" + ", ".join(xs) + "]"
    ),
    st.sampled_from(["true", "false", '"robot"', "'x'", "[[0, 0], [1e308, 0]]", "[", '"', "{a = 1}", ""]),
)
values = st.one_of(numbers, texts, profiles, literals)
keys = st.one_of(
    st.sampled_from(sorted(SCHEMA)),
    st.sampled_from(sorted(SCHEMA)).map(lambda k: k + ".x"),
    texts,
)
plausible_profiles = st.tuples(
    st.floats(0, 200), st.floats(0, 50), st.floats(0, 30), st.sampled_from(["", " order fifo", " rate 1mbit"])
).map(lambda t: f"delay {t[0]:.3g}ms {t[1]:.3g}ms loss {t[2]:.3g}%{t[3]}")


def _plausible(key: str):
    """Values near the key's default: most of them valid, so that many examples run."""
    default = SCHEMA[key].default
    if key.startswith("links."):
        return plausible_profiles
    if isinstance(default, bool):
        return st.sampled_from(["true", "false"])
    if isinstance(default, int | float):
        top = max(2.0 * abs(default), 1.0)
        return st.one_of(st.just(repr(default)), st.floats(-1.0, top).map(lambda x: f"{x:.4g}"))
    return st.just(_toml_value(default))


known = st.sampled_from(sorted(SCHEMA)).flatmap(lambda k: _plausible(k).map(lambda v: f"{k}={v}"))
wild = st.tuples(keys, values).map(lambda kv: f"{kv[0]}={kv[1]}")
overrides = st.lists(st.one_of(known, known, wild), max_size=4)

toml_values = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.booleans(),
    texts,
    profiles,
    st.lists(st.floats(allow_nan=True), max_size=3),
)
config_files = st.one_of(
    st.none(),
    st.none(),
    st.dictionaries(st.sampled_from(sorted(SCHEMA)), toml_values, max_size=4).map(
        lambda flat: tomli_w.dumps(unflatten(flat)).encode()
    ),
    st.dictionaries(st.sampled_from(sorted(SCHEMA)), toml_values, max_size=4).map(
        lambda flat: "".join(f"{k!s} = {json.dumps(v)}\n" for k, v in flat.items()).encode()
    ),
    st.binary(max_size=64),
)


def _strict_json(text: str) -> dict:
    def refuse(constant: str):
        raise AssertionError(f"not JSON: {constant} in the output")

    value = json.loads(text, parse_constant=refuse)
    assert isinstance(value, dict)
    return value


def _sim(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as e:  # argparse's one-line error
            code = e.code
    return code, out.getvalue(), err.getvalue()


@FUZZ
@given(overrides, config_files)
@example(["camera.fps=30\nrobot.tick_ms=0"], None)  # a newline once dropped the rest silently
@example(["links.controller_robot=delay 5ms\0loss 1%"], None)
@example(["seed=１２"], None)
@example(["0\x850=0"], None)  # a line break of str.splitlines (NEL) in a key once split the line
@example(['trajectory.file="unterminated'], None)
@example(["trajectory.kind=csv", "trajectory.file=/dev/zero"], None)
@example(["trajectory.kind=polyline", "trajectory.waypoints_mm=[[0, 0], [nan, 0]]"], None)
@example([], b"")
@example([], b"\x00\xff")
@example([], b"duration_s = nan\n")
@example(["slip.edges_mm_s=[400"], None)
@example(["links.controller_robot=rate 1kbit limit 1000000"], None)  # a clean, slow link
def test_sim_config_and_profiles_give_a_run_or_one_line(items, config):
    with tempfile.TemporaryDirectory() as tmp:
        argv = list(SIM)
        for item in items:
            argv += ["--set", item]
        if config is not None:
            path = Path(tmp) / "c.toml"
            path.write_bytes(config)
            argv += ["--config", str(path)]
        out_dir = Path(tmp) / "run"
        argv += ["--out", str(out_dir)]
        code, out, err = _sim(argv)
        event("clean run" if code == 0 else "refused")
        assert "Traceback" not in err
        if code == 0:
            summary = _strict_json(out)
            assert err == "" and summary["duration_s"] == 0.5
            _strict_json((out_dir / "result.json").read_text())
        else:
            assert code == 2, err
            assert out == "" and len(err.strip().splitlines()) == 1, err
