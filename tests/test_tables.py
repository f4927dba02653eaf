"""The paper's tables from benchmark results."""

import json

import pytest

from vlarmor.cli import main
from vlarmor.errors import VlarmorError
from vlarmor.report.tables import paper_tables, table_four, table_one, table_two


def _result(fr: dict, fr_std: dict, seeds=(0, 1, 2)) -> dict:
    return {"commit": "abcdef1234", "metrics": {"fr": fr, "fr_std": fr_std},
            "details": {"seeds": list(seeds), "episodes_per_task": 50}}


def test_table_one_rows_are_suite_and_attack_with_mean_and_std():
    fr = {"tiny-ar": {"clean": {"object": 0.1, "goal": 0.3, "average": 0.2},
                      "agsd": {"object": 0.9, "goal": 1.0, "average": 0.95}}}
    std = {"tiny-ar": {"clean": {"object": 0.01, "goal": 0.02},
                       "agsd": {"object": 0.005, "goal": 0.0}}}
    md = table_one(_result(fr, std)).markdown().splitlines()
    assert md[2] == "| Suite | Attack | tiny-ar |"
    assert md[4:] == ["| object | Clean | 10.0 ± 1.0 |", "| object | AGSD | 90.0 ± 0.5 |",
                      "| goal | Clean | 30.0 ± 2.0 |", "| goal | AGSD | 100.0 ± 0.0 |",
                      "| average | Clean | 20.0 |", "| average | AGSD | 95.0 |"]


def test_table_two_bolds_the_lowest_fr_of_each_row_and_one_seed_has_no_std():
    fr = {"original": {"clean": {"object": 0.2}, "agsd": {"object": 0.9}},
          "af": {"clean": {"object": 0.25}, "agsd": {"object": 0.8}},
          "sarf": {"clean": {"object": 0.2}, "agsd": {"object": 0.3}}}
    table = table_two(_result(fr, {}, seeds=(0,)))
    md = table.markdown().splitlines()
    assert md[4] == "| object | Clean | **20.0** | 25.0 | **20.0** |"  # a tie: both bold
    assert md[5] == "| object | AGSD | 90.0 | 80.0 | **30.0** |"
    assert r"\textbf{30.0}" in table.latex()
    assert "1 seed;" in table.title and "commit abcdef1" in table.title


def test_table_four_lists_the_ablations_under_their_conditions():
    fr = {"sarf": {"clean": {"spatial": 0.15}, "random": {"spatial": 0.2},
                   "agsd": {"spatial": 0.3}},
          "sarf-without-pcad": {"clean": {"spatial": 0.16}, "agsd": {"spatial": 0.8}}}
    std = {"sarf": {"clean": {"spatial": 0.01}, "agsd": {"spatial": 0.02}},
           "sarf-without-pcad": {"clean": {"spatial": 0.0}, "agsd": {"spatial": 0.1}}}
    table = table_four(_result(fr, std))
    assert table.header == ["Suite", "Variant", "Clean", "AGSD"]
    assert table.rows == [["spatial", "w/o L_pcad", "16.0 ± 0.0", "80.0 ± 10.0"],
                          ["spatial", "Full SARF", "15.0 ± 1.0", "30.0 ± 2.0"]]
    assert r"80.0 $\pm$ 10.0" in table.latex()
    assert table_four(_result({"sarf": fr["sarf"]}, {})) is None  # no ablations measured


def test_report_reads_the_result_folder_and_names_a_bad_one(tmp_path, capsys):
    fr = {"tiny-ar": {"clean": {"object": 0.1}}}
    (tmp_path / "attacks.json").write_text(json.dumps(_result(fr, {})))
    assert main(["report", "--results", str(tmp_path), "--out", str(tmp_path / "out")]) == 0
    assert "| object | Clean | 10.0 |" in (tmp_path / "out" / "tables.md").read_text()
    assert (tmp_path / "out" / "tables.tex").read_text().startswith(r"\begin{table}")
    capsys.readouterr()
    assert main(["report", "--results", str(tmp_path / "none"), "--out", str(tmp_path)]) == 2
    assert "no attacks.json or defenses.json" in capsys.readouterr().err
    (tmp_path / "defenses.json").write_text("{}")
    with pytest.raises(VlarmorError, match="is not a benchmark result"):
        paper_tables(tmp_path)


def test_report_takes_tables_two_and_four_from_a_named_file(tmp_path):
    fr = {"original": {"clean": {"goal": 0.1}}, "sarf": {"clean": {"goal": 0.2}}}
    (tmp_path / "defenses.json").write_text(json.dumps(_result({"original": {}}, {})))
    (tmp_path / "defenses_part.json").write_text(json.dumps(_result(fr, {})))
    assert main(["report", "--results", str(tmp_path), "--defenses", "defenses_part.json",
                 "--out", str(tmp_path / "out")]) == 0
    assert "| goal | Clean | **10.0** | 20.0 |" in (tmp_path / "out" / "tables.md").read_text()
    with pytest.raises(VlarmorError, match="no attacks.json or none.json"):
        paper_tables(tmp_path, "none.json")
