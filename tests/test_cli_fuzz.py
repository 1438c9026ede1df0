"""Fuzzing the command line (hypothesis, bounded examples): any value of any config key or flag
ends in exit 0, or in exit 2 with exactly one line on stderr; never a traceback (exit 1)."""

from __future__ import annotations

import contextlib
import io
import math
import re

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from stigmarl import cli
from stigmarl.config import EnvConfig
from stigmarl.experiments import runner
from stigmarl.experiments.protocol import Protocol
from stigmarl.training import TrainConfig

ENV_KEYS = tuple(EnvConfig.__dataclass_fields__)
TRAIN_KEYS = TrainConfig.keys()
PROTOCOL_KEYS = Protocol.keys()


def _float_text(x: float) -> str:
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return repr(x)


_scalars = st.one_of(
    st.integers().map(str),
    st.integers(min_value=-(10**40), max_value=10**40).map(str),
    st.sampled_from(["0", "1", "-1", "2", "3", "10**12", "1e400", "99999999999999999999"]),
    st.floats(allow_nan=True, allow_infinity=True).map(_float_text),
    st.sampled_from(["true", "false"]),
    st.text(max_size=12),
    st.text(max_size=12).map(lambda s: '"' + s.replace("\\", "").replace('"', "") + '"'),
    st.sampled_from(['"paper"', '"smoke"', '"hybrid"', '"random"', '"/dev/null"', '"."']),
)
VALUES = st.one_of(
    _scalars,
    st.lists(_scalars, max_size=5).map(lambda xs: "[" + ", ".join(xs) + "]"),
)
"""The text of a ``--set KEY=VALUE`` value: TOML literals of every type and size, and junk."""


def _check(code: int, err: str) -> None:
    assert "Traceback" not in err, err
    assert code in (0, 2), (code, err)
    if code == 2:
        assert err.count("\n") == 1, err
        assert re.match(r"stigmarl: error: [^\s:]+: \S", err), err  # <what>: <reason>


def _main(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(argv)
    return code, err.getvalue()


@settings(max_examples=150)
@given(key=st.sampled_from(ENV_KEYS), value=VALUES, command=st.sampled_from(["run", "config"]))
@example(key="max_steps", value="99999999999999999999", command="run")  # issue 14's cases
@example(key="max_steps", value=str(10**12), command="run")
@example(key="battery_bins", value=str(10**12), command="run")
@example(key="height", value="true", command="run")
@example(key="map_file", value='"/dev/null"', command="run")
def test_any_env_key_value(key, value, command):
    """Through ``config`` (resolution only) and ``run`` (one smoke episode: allocation too)."""
    _check(*_main([command, "--preset", "smoke", "--set", f"{key}={value}"]))


class _Ran(BaseException):  # not an Exception: main() must not take it for an error
    """Raised by the stand-in runner: the config was accepted."""


@settings(max_examples=100)
@given(key=st.sampled_from(PROTOCOL_KEYS + TRAIN_KEYS), value=VALUES)
@example(key="eval_seed", value="true")  # issue 14's cases
@example(key="dropouts", value="[true, false]")
@example(key="episodes", value=str(10**20))
@example(key="env_preset", value="[]")
def test_any_protocol_or_training_key_value(tmp_path_factory, key, value):
    def accepted(*args, **kwargs):
        raise _Ran

    out = tmp_path_factory.mktemp("fuzz") / "out"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(runner, "reproduce", accepted)
        try:
            code, err = _main(
                ["reproduce", "--preset", "smoke", "--set", f"{key}={value}", "--out", str(out)],
            )
        except _Ran:
            return  # a valid protocol: the run itself is tested elsewhere
    _check(code, err)


FLAGS = {
    "run": ["--seed", "--map-index", "--comm", "--dropout", "--method"],
    "train": ["--seed", "--episodes", "--checkpoint-every", "--method"],
    "evaluate": ["--seed", "--seeds", "--maps", "--method", "--comm", "--dropout"],
    "reproduce": ["--workers", "--backend", "--preset"],
    "replay": ["--seed", "--run-seed", "--map-index", "--maps", "--every", "--cell-px", "--fps"],
    "map": ["--seed", "--map-index"],
}
_flag_values = st.one_of(
    st.integers(min_value=-(10**30), max_value=10**30).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(_float_text),
    st.text(max_size=10).filter(lambda s: not s.startswith("-")),
    st.sampled_from(["global", "local", "0.5", "2", "hybrid", "random", "ray", "quick"]),
)


@settings(max_examples=150)
@given(data=st.data())
def test_any_flag_value_is_parsed_or_refused_in_one_line(tmp_path_factory, data):
    """Every flag of every command through the parser and the comm check (the command bodies
    are stand-ins: a valid value may mean a long run; `run` is real and cheap)."""
    command = data.draw(st.sampled_from(sorted(FLAGS)))
    flags = data.draw(
        st.lists(st.sampled_from(FLAGS[command]), min_size=1, max_size=3, unique=True)
    )
    out = tmp_path_factory.mktemp("fuzz")
    argv = [command, "--preset", "smoke"] if command != "reproduce" else [command]
    if command in ("train", "evaluate"):
        argv += [
            "--method",
            "random" if command == "evaluate" else "hybrid",
            "--out",
            str(out / "o"),
        ]
    if command == "replay":
        argv += ["--method", "random", "--out", str(out / "r.gif")]
    for flag in flags:
        argv += [flag, data.draw(_flag_values)]
    with pytest.MonkeyPatch.context() as mp:
        if command != "run":
            for name in ("train", "evaluate", "reproduce", "replay", "map"):
                mp.setitem(cli._COMMANDS, name, lambda args: 0)
        code, err = _main(argv)
    _check(code, err)
