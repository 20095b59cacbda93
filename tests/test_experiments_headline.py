"""``vaicam headline``: the README's headline table from a run's results.json."""

from __future__ import annotations

import json

import pytest

from vaicam.cli import main
from vaicam.experiments.headline import MARK_END, MARK_START, headline_markdown

SPEEDS = [0.01, 0.2, 0.5]
README = ("# vaicam\n\nSome prose the engineers write by hand.\n\n"
          f"{MARK_START}\nold table\n{MARK_END}\n\nMore prose after the table.\n")


def _results() -> dict:
    return {"profile": "paper", "data_variant": "paper",
            "ma": {"speeds_mps": SPEEDS, "eta": [0.9, 3.0, 9.25]},
            "control": {"speeds_mps": SPEEDS,
                        "rmse_n": {"dfc": [1.4, 1.5, 2.0], "dfc_tuned": [0.058, 0.061, 0.066],
                                   "oracle": [0.9, 1.7, 2.5], "vaicam": [0.65, 1.07, 1.87]},
                        "n_traj": {"vaicam": [10, 10, 10]}},
            "provenance": {"vaicam": "0.1.0", "git": {"commit": "a" * 40, "dirty": False},
                           "ended_utc": "2026-12-15T03:22:34+00:00"}}


@pytest.fixture
def run_dir(tmp_path):
    run = tmp_path / "results" / "paper"
    run.mkdir(parents=True)
    (run / "results.json").write_text(json.dumps(_results()))
    return run


def test_table_has_paper_ours_and_the_tuned_dfc():
    md = headline_markdown(_results(), "results/paper")
    assert ("| v [m/s] | DFC (paper) [N] paper / ours | DFC tuned [N] ours | "
            "ORACLE [N] paper / ours | VAICAM [N] paper / ours |") in md
    assert "| 0.2 | 2.2 / 1.5 | 0.061 | 3.51 / 1.7 | 2.07 / 1.07 |" in md   # paper's Table 4
    assert "| **mean** |" in md and "10 test lines per speed" in md
    assert "than DFC (paper) at 3/3 speeds (paper: 2/3)" in md  # paper 0.01: 2.0579 < 2.0676
    assert "than DFC tuned at 0/3 speeds (not in the paper)" in md
    assert "9.25 (paper 5.54, its Table 3)" in md
    assert "`vaicam headline --run results/paper`" in md and "commit `aaaaaaaaaaaa`" in md


def test_prints_the_table(run_dir, capsys):
    assert main(["headline", "--run", str(run_dir)]) == 0
    out = capsys.readouterr().out
    assert out == headline_markdown(_results(), str(run_dir))


def test_replaces_only_the_block_between_the_markers(run_dir, tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(README)
    assert main(["headline", "--run", str(run_dir), "--readme", str(readme)]) == 0
    text = readme.read_text()
    head, rest = text.split(MARK_START)
    block, tail = rest.split(MARK_END)
    assert head == "# vaicam\n\nSome prose the engineers write by hand.\n\n"
    assert tail == "\n\nMore prose after the table.\n"
    assert "old table" not in block and "| **mean** |" in block
    assert main(["headline", "--run", str(run_dir), "--readme", str(readme)]) == 0
    assert readme.read_text() == text                        # idempotent
    assert sorted(p.name for p in tmp_path.iterdir()) == ["README.md", "results"]  # no temp


def test_a_run_without_results_json_is_one_line_exit_2(tmp_path, capsys):
    assert main(["headline", "--run", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no results.json" in err[0]


def test_a_readme_without_markers_is_one_line_exit_2_and_unchanged(run_dir, tmp_path, capsys):
    readme = tmp_path / "README.md"
    readme.write_text("# vaicam\n\nno markers here\n")
    assert main(["headline", "--run", str(run_dir), "--readme", str(readme)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and MARK_START in err[0]
    assert readme.read_text() == "# vaicam\n\nno markers here\n"
    readme.write_text(f"{MARK_END}\n{MARK_START}\n")          # in the wrong order
    assert main(["headline", "--run", str(run_dir), "--readme", str(readme)]) == 2


def test_results_without_experiment_ii(tmp_path, capsys):
    (tmp_path / "results.json").write_text(json.dumps({"profile": "quick", "control": None}))
    assert main(["headline", "--run", str(tmp_path)]) == 2
    assert "no Experiment II results" in capsys.readouterr().err


def test_the_repository_readme_has_the_markers():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert text.count(MARK_START) == 1 and text.count(MARK_END) == 1


def test_the_source_line_names_the_runs_commit_or_says_it_is_not_recorded(run_dir, capsys):
    """The headline read 'commit unknown': it names the commit of the run's provenance,
    says when that had uncommitted changes, and warns (stderr) when none is recorded."""
    res = _results()
    res["provenance"]["git"] = {"commit": "b" * 40, "dirty": True}
    assert "commit `bbbbbbbbbbbb` with uncommitted changes" in headline_markdown(res, "R")
    res["provenance"]["git"] = {"commit": "unknown", "dirty": "unknown"}
    md = headline_markdown(res, "R")
    assert "commit not recorded in its results.json" in md and "commit unknown" not in md
    (run_dir / "results.json").write_text(json.dumps(res))
    assert main(["headline", "--run", str(run_dir)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "records no git commit" in err[0]


def test_an_fci_run_fills_its_own_block_with_true_and_measured(tmp_path, capsys):
    from vaicam.experiments.headline import MARKS

    res = _results()
    res["plant_hardware"] = "fci"
    res["control"]["rmse_true_n"] = {k: [0.5 * x for x in v]
                                     for k, v in res["control"]["rmse_n"].items()}
    run = tmp_path / "fci"
    run.mkdir()
    (run / "results.json").write_text(json.dumps(res))
    start, end = MARKS["fci"]
    readme = tmp_path / "README.md"
    readme.write_text(README + f"\n{start}\n{end}\n")
    assert main(["headline", "--run", str(run), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert "old table" in text                      # the ideal block is untouched
    block = text.split(start)[1].split(end)[0]
    assert "`fci` plant" in block and "| 0.2 | 0.75 / 1.5 | 0.0305 / 0.061 |" in block
    assert "On the true force VAICAM has a lower RMSE than DFC (paper) at 3/3" in block
