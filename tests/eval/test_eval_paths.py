"""Paths inside an evaluation's files stay inside its folder, and a broken episodes.csv or
config.yaml is one line (RELIABILITY row 27): eval.merge and eval.rebuild read and write only
under the folders given on the command line."""

from __future__ import annotations

import pytest

from crrl_mj.cli import CliError, run_cli


def _evaluation(folder, mcap: str):
    folder.mkdir(parents=True)
    (folder / "config.yaml").write_text("scenarios: [straight]\nconditions: [A]\n")
    (folder / "episodes.csv").write_text(f"condition,scenario,episode,vehicle,mcap\nA,straight,0,v2,{mcap}\n")
    return folder


@pytest.mark.parametrize("mcap", ["../outside.mcap", "/tmp/elsewhere.mcap", "mcap/../../outside.mcap"])
def test_merge_and_rebuild_refuse_mcap_paths_that_leave_the_folder(tmp_path, mcap, capsys):
    from crrl_mj.eval import merge, rebuild

    (tmp_path / "outside.mcap").write_bytes(b"not to be copied")
    base = _evaluation(tmp_path / "base", "mcap/a.mcap")
    replace = _evaluation(tmp_path / "replace", mcap)
    out = tmp_path / "merged"
    with pytest.raises(CliError, match="leaves the folder") as info:
        merge.merge(base, replace, out, rebuild_report=False)
    assert "\n" not in str(info.value) and not out.exists()
    assert run_cli(merge.main, [f"base={base}", f"replace={replace}", f"out={out}"]) == 1
    assert len(capsys.readouterr().err.strip().splitlines()) == 1 and not out.exists()
    with pytest.raises(CliError, match="leaves the folder"):
        rebuild.rebuild(replace)
    assert not (replace / "report.md").exists()


@pytest.mark.parametrize(("episodes", "config", "message"), [
    ("condition,scenario\n\"A,straight\n", "scenarios: [straight]\n", "episodes.csv"),
    ("a,b\n1,2\n", "scenarios: [straight]\n", "lacks the column"),
    ("condition,scenario\nA,straight\n", "scenarios: [straight\n", "config.yaml is not readable"),
    ("condition,scenario\nA,straight\n", "- a list\n", "not a mapping"),
    ("", "scenarios: [straight]\n", "episodes.csv"),
])
def test_broken_evaluation_files_are_one_line_errors(tmp_path, episodes, config, message, capsys):
    from crrl_mj.eval import rebuild

    run = tmp_path / "run"
    run.mkdir()
    (run / "episodes.csv").write_text(episodes)
    (run / "config.yaml").write_text(config)
    assert run_cli(rebuild.main, [f"run={run}"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


@pytest.mark.parametrize("mcap", ["config.yaml", "episodes.csv", "report.md", "mcap/notes.txt"])
def test_merge_links_only_mcap_logs_so_it_never_writes_into_its_inputs(tmp_path, mcap):
    from crrl_mj.eval import merge

    base = _evaluation(tmp_path / "base", "mcap/a.mcap")
    replace = _evaluation(tmp_path / "replace", mcap)
    before = {f: (replace / f).read_bytes() for f in ("config.yaml", "episodes.csv")}
    with pytest.raises(CliError, match="not an MCAP file under mcap/"):
        merge.merge(base, replace, tmp_path / "merged", rebuild_report=False)
    assert not (tmp_path / "merged").exists()
    assert {f: (replace / f).read_bytes() for f in before} == before
