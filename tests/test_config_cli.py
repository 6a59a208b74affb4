"""svae_torchrl.config_cli: a dataclass as flags and config files, one validator per field for every source."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Annotated

import pytest

from svae_torchrl.arg_types import one_of
from svae_torchrl.config_cli import (
    ConfigError,
    ConfigParser,
    NonNegativeFloat,
    PositiveInt,
    check_fields,
    load_config_file,
    write_config_file,
)
from svae_torchrl.cvae.config import TrainConfig


@dataclass(frozen=True)
class Toy:
    """A config of every kind of field the parser supports."""

    steps: PositiveInt = 3  # optimiser steps
    noise: NonNegativeFloat = 0.5  # exploration std, 100% = one std
    mode: Annotated[str, one_of(("fast", "slow"), "mode")] = "fast"  # how to run
    sizes: tuple[PositiveInt, ...] = (4, 4)  # hidden layers

    # A comment above a field (after a blank line) belongs to no field.
    out_dir: str = "runs/toy"  # where it goes:
    #   continued on the next line
    progress: bool = True

    def __post_init__(self) -> None:
        check_fields(self)


def test_a_dataclass_becomes_typed_flags_with_its_comments_as_help(capsys):
    parser = ConfigParser(Toy, prog="toy")
    parser.add_argument("--install", action="store_true")
    config, extra = parser.parse(["--steps", "7", "--sizes", "8,16", "--progress", "--mode=slow", "--out_dir", "x",
                                  "--install"])
    assert config == Toy(steps=7, sizes=(8, 16), progress=True, mode="slow", out_dir="x") and extra.install
    assert parser.parse(["--progress", "false"])[0].progress is False
    assert parser.parse([])[0] == Toy()
    with pytest.raises(SystemExit):
        parser.parse(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--steps INT optimiser steps (default: 3)" in text
    assert "--sizes INT,... hidden layers (default: 4,4)" in text
    assert "100% = one std" in text and "where it goes: continued on the next line (default: \"runs/toy\")" in text
    assert "belongs to no field" not in text
    assert "--out-dir" not in text  # one spelling: the field's own
    with pytest.raises(ConfigError, match="did you mean --out_dir"):
        parser.parse(["--out-dir", "x"])


@pytest.mark.parametrize(("argv", "message"), [
    (["--steps", "0"], "argument --steps: expected an integer >= 1, got '0'"),
    (["--sizes", "4,0"], "argument --sizes: expected an integer >= 1, got '0'"),
    (["--noise", "-1"], "argument --noise: expected a number >= 0, got '-1'"),
    (["--mode", "medium"], "unknown mode 'medium'; choose from fast, slow"),
    (["--progress", "yes"], "expected true or false, got 'yes'"),
    (["--stesp", "3"], "unknown config key --stesp; did you mean --steps, --sizes? (keys: steps, noise, mode"),
    (["--ste", "3"], "unknown config key --ste"),  # no abbreviations
    (["3"], "expected --key value, got '3'"),
    (["--steps", "100000000000000000000"], "--steps: expected an integer <= 1000000000 (the ceiling of this count)"),
    (["--sizes", "4," + "9" * 5000],  # beyond Python's digit limit: refused, and shown cut
     "--sizes: expected an integer >= 1, got '99999999999999999999'... (5000 characters)"),
])
def test_a_bad_flag_is_a_config_error_naming_it(argv, message):
    with pytest.raises(ConfigError) as err:
        ConfigParser(Toy).parse(argv)
    assert message in str(err.value)


def test_a_value_is_validated_the_same_from_a_flag_a_file_and_python(tmp_path):
    path = tmp_path / "toy.json"
    path.write_text(json.dumps({"steps": 0}))
    messages = []
    for attempt in (lambda: ConfigParser(Toy).parse(["--steps", "0"]), lambda: load_config_file(Toy, path),
                    lambda: Toy(steps=0)):
        with pytest.raises(ConfigError) as err:
            attempt()
        messages.append(str(err.value))
    assert all(m.endswith("expected an integer >= 1, got '0'") for m in messages), messages
    for value, message in [(True, "steps: expected an integer, got True"), (2.5, "expected an integer, got 2.5"),
                           ("3", "expected an integer, got '3'")]:
        with pytest.raises(ConfigError, match=message):
            Toy(steps=value)
    assert Toy(sizes=[8, 8]).sizes == (8, 8)  # lists become tuples


def test_a_config_file_round_trips_and_flags_override_it(tmp_path):
    config = TrainConfig.from_args(["--objective", "variational_mi", "--lmbda", "0.3", "--complex_skill", "backflip",
                                    "--wavenet_dilations", "1,2", "--progress", "false"])
    path = write_config_file(config, tmp_path / "run" / "config.json")
    assert json.loads(path.read_text())["subskills"] == ["jump", "roll"]
    assert TrainConfig.from_args(["--config", str(path)]) == config
    changed = TrainConfig.from_args(["--config", str(path), "--lmbda", "1", "--complex_skill", "spinkick"])
    assert (changed.lmbda, changed.objective, changed.subskills) == (1.0, "variational_mi", ("kick", "spin", "jump"))
    toml = tmp_path / "run.toml"  # hand-written TOML: an int for a float, a list for a tuple
    toml.write_text('objective = "cvae"\nlr = 1\nsubskills = ["kick"]\n')
    expected = TrainConfig(objective="cvae", lr=1.0, subskills=("kick",))
    assert TrainConfig.from_args(["--config", str(toml)]) == expected


@pytest.mark.parametrize(("text", "message"), [
    ('{"stpes": 3}', "unknown config key stpes; did you mean steps? (keys: objective, complex_skill"),
    ('{"steps": -1}', "steps: expected an integer >= 1, got '-1'"),
    ('{"subskills": "kick"}', "subskills: expected a list (items: a string), got 'kick'"),
    ('{"objective": "elbo"}', "objective: unknown objective 'elbo'"),
    ('{"steps": 3', "not a valid JSON file"),
    ("[1, 2]", "expected an object of config keys, got list"),
    ('{"latent_dim": 100000000000000000000}', "latent_dim: expected an integer <= 1000000000 (the ceiling"),
    ('{"batch_size": 1e20}', "batch_size: expected an integer, got 1e+20"),
    ('{"seed": 5000000000}', "seed: expected an integer <= 4294967295"),
    ('{"lr": 1' + "0" * 400 + "}", "lr: expected a finite number, got an integer of 401 digits"),
    ('{"steps": ' + "[" * 100_000 + "]" * 100_000 + "}", "not a valid JSON file"),
])
def test_a_bad_config_file_names_the_file_and_the_key(tmp_path, text, message):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        TrainConfig.from_args(["--config", str(path)])
    assert str(err.value).startswith(f"{path}: ") and message in str(err.value), str(err.value)


def test_a_config_file_that_is_a_fifo_is_refused_at_once_saying_so(tmp_path):
    path = tmp_path / "config.json"
    os.mkfifo(path)  # opening it for reading would block until a writer came
    with pytest.raises(ConfigError, match=r"config\.json cannot be opened read-only as a regular file: it is a FIFO"):
        TrainConfig.from_args(["--config", str(path)])
