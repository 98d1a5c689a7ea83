"""Experiments as files: TOML overrides applied over a stage's frozen config."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import pytest

from rcmact_cli.core.config import apply_overrides, doc, field_help, load_overrides, replace_given
from rcmact_cli.core.errors import ConfigError, InputError


@dataclass(frozen=True)
class Inner:
    m: float = doc(0.8, help="A decay.")
    n: int = doc(3, help="A count.")

    def __post_init__(self):
        if self.n < 1:
            raise ConfigError("n", self.n, "must be at least 1")


@dataclass(frozen=True)
class Outer:
    name: str = doc("x", help="A name.")
    flag: bool = doc(False, help="A switch.")
    size: Optional[tuple[int, int]] = doc(None, help="W, H.")
    out: Path = doc(Path("o"), help="A folder.")
    inner: Inner = doc(default_factory=Inner, help="Nested settings.")


def test_overrides_apply_over_the_base_with_types_and_nested_tables(tmp_path):
    base = Outer(inner=Inner(m=0.5))
    got = apply_overrides(base, {"flag": True, "size": [32, 24], "out": "runs", "inner": {"n": 5}}, tmp_path / "f.toml")
    assert got == Outer(flag=True, size=(32, 24), out=Path("runs"), inner=Inner(m=0.5, n=5))  # m kept from the base
    assert apply_overrides(base, {"inner": {"m": 1}}, tmp_path / "f.toml").inner.m == 1.0  # int read as float
    assert apply_overrides(base, {}, tmp_path / "f.toml") == base


@pytest.mark.parametrize("data, key, why", [
    ({"nmae": "y"}, "nmae", "unknown key"),
    ({"inner": {"k": 1}}, "inner.k", "unknown key"),
    ({"flag": 1}, "flag", "true or false"),
    ({"inner": {"n": 2.5}}, "inner.n", "integer"),
    ({"inner": {"n": True}}, "inner.n", "integer"),
    ({"inner": 3}, "inner", "table"),
    ({"size": [1, 2, 3]}, "size", "2 values"),
    ({"out": 5}, "out", "path"),
    ({"inner": {"n": 0}}, "inner.n", "at least 1"),  # the field's own check, named in the file
    ({"name": "y"}, "name", "unknown key"),  # skipped: a command argument
])
def test_bad_values_name_the_file_and_the_key(tmp_path, data, key, why):
    with pytest.raises(InputError) as e:
        apply_overrides(Outer(), data, tmp_path / "exp.toml", skip=("name",))
    assert str(e.value).startswith(f"{tmp_path / 'exp.toml'}: {key}: ") and why in str(e.value)


def test_load_overrides_reads_toml_and_reports_bad_files(tmp_path):
    f = tmp_path / "exp.toml"
    f.write_text('flag = true\n[inner]\nm = 0.6\n')
    assert load_overrides(Outer(), f) == Outer(flag=True, inner=Inner(m=0.6))
    assert load_overrides(Outer(), None) == Outer()
    f.write_text("flag = \n")
    with pytest.raises(InputError, match="not valid TOML"):
        load_overrides(Outer(), f)
    with pytest.raises(InputError, match="config file not found"):
        load_overrides(Outer(), tmp_path / "missing.toml")


def test_given_options_apply_over_the_file_and_help_shows_defaults():
    assert replace_given(Outer(flag=True), flag=None, name="z") == Outer(flag=True, name="z")
    assert field_help(Inner, "m", with_default=True) == "A decay. Default: 0.8."
    assert field_help(Outer, "flag", with_default=True) == "A switch. Default: off."
    assert field_help(Outer, "size", with_default=True) == "W, H."
