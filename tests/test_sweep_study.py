"""Tests for the study file of ``canconsensus sweep`` (canconsensus.studies.sweep.study):
bad values are one line naming the file, through the API and the CLI."""

from __future__ import annotations

from pathlib import Path

import pytest

from canconsensus.cli.main import main
from canconsensus.errors import ScenarioError
from canconsensus.studies.sweep import load_study


@pytest.mark.parametrize(("text", "message"), [
    ("[sweep]\nstate_bits = []\n", r"study.toml: sweep.state_bits: needs at least one value"),
    ("[sweep]\nseeds = []\n", r"study.toml: sweep.seeds: needs at least one value"),
    ("[sweep]\nstate_bits = [1]\n", r"study.toml: sweep.state_bits: must hold integers in 2..32"),
    ("[sweep]\nstate_bits = [40]\n", r"study.toml: sweep.state_bits: must hold integers in 2..32"),
    ("[sweep]\nfollowers = [0]\n", r"study.toml: sweep.followers: must hold integers in 1..120"),
    ("[sweep]\nseeds = [-1]\n", r"study.toml: sweep.seeds: must hold non-negative integers"),
    ("[sweep]\nperiod = [0.01]\nperiods = [0.02]\n",
     r"study.toml: sweep.periods: the same axis as sweep.period"),
])
def test_bad_study_values_are_one_line_naming_the_file(tmp_path: Path, text: str,
                                                        message: str) -> None:
    study = tmp_path / "study.toml"
    study.write_text(text, encoding="utf-8")
    with pytest.raises(ScenarioError, match=message) as info:
        load_study(study)
    assert "\n" not in str(info.value)


def test_bad_study_through_the_cli_is_one_line_and_no_folder(tmp_path: Path, capsys) -> None:
    study = tmp_path / "study.toml"
    study.write_text("[sweep]\nstate_bits = [1]\n", encoding="utf-8")
    out = tmp_path / "never"
    assert main(["sweep", "--study", str(study), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "study.toml: sweep.state_bits" in err[0]
    assert not out.exists()


def test_study_file_with_a_byte_order_mark(tmp_path: Path) -> None:
    study = tmp_path / "study.toml"
    study.write_bytes(b"\xef\xbb\xbf[sweep]\nstate_bits = [4, 8]\n")  # as Windows editors save
    assert load_study(study)["state_bits"] == (4, 8)
