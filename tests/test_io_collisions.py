"""No output may overwrite an input (issue 25): the same path, a hard link, a second name
through a symbolic link, or an output folder that holds an input."""

from __future__ import annotations

import os

import pytest

from voxlung.errors import OutputPathError
from voxlung.io.outputs import check_not_inputs


@pytest.fixture
def ct(tmp_path):
    p = tmp_path / "ct.nii.gz"
    p.write_bytes(b"not really a CT")
    return p


def test_distinct_paths_pass(tmp_path, ct):
    check_not_inputs({"--out": tmp_path / "labels.nii.gz"}, {"CT": ct})
    check_not_inputs([("--out folder", tmp_path / "run", True)], {"CT": ct, "mask": None})


@pytest.mark.parametrize("name", ["same", "relative", "dotdot"])
def test_the_same_path_under_another_spelling_is_refused(tmp_path, ct, monkeypatch, name):
    monkeypatch.chdir(tmp_path)
    out = {"same": ct, "relative": "ct.nii.gz", "dotdot": tmp_path / "x" / ".." / ct.name}[name]
    (tmp_path / "x").mkdir()
    with pytest.raises(OutputPathError, match="never overwrites an input"):
        check_not_inputs({"--out": out}, {"CT": ct})


def test_a_hard_link_is_the_same_file(tmp_path, ct):
    link = tmp_path / "other-name.nii.gz"
    os.link(ct, link)
    with pytest.raises(OutputPathError, match="CT"):
        check_not_inputs({"--out": link}, {"CT": ct})


def test_a_symbolic_link_is_the_same_file(tmp_path, ct):
    (tmp_path / "d").mkdir()
    (tmp_path / "alias").symlink_to(tmp_path)
    with pytest.raises(OutputPathError):
        check_not_inputs({"--out": tmp_path / "alias" / ct.name}, {"CT": ct})


def test_an_output_folder_holding_an_input_is_refused(tmp_path, ct):
    with pytest.raises(OutputPathError, match="holds the CT"):
        check_not_inputs([("--out folder", tmp_path, True)], {"CT": ct})
    # as a file output the same folder name is no collision with the file inside it
    check_not_inputs([("--json", tmp_path / "r.json", False)], {"CT": ct})


def _phantom_ct(tmp_path):
    import numpy as np

    from voxlung.grid import VoxelGrid
    from voxlung.io import write_image

    ct = np.full((12, 12, 12), -800.0, np.float32)
    ct[:, :2] = 40.0
    p = tmp_path / "ct.nii.gz"
    write_image(p, ct, VoxelGrid((12, 12, 12), (2.0, 2.0, 2.0)))
    return p


@pytest.mark.parametrize("argv", [
    ["register", "{ct}", "{other}", "-o", "{ct}"],
    ["register", "{ct}", "{other}", "-o", "{link}"],
    ["register", "{other}", "{ct}", "-o", "out.nii.gz", "--json", "{ct}"],
    ["segment", "{ct}", "--out", "{ct}"],
    ["segment", "{ct}", "--out", "{link}"],
])
def test_commands_refuse_to_overwrite_an_input(tmp_path, monkeypatch, capsys, argv):
    """Before this check, both commands replaced the CT with their output and exited 0."""
    from voxlung.cli import main

    monkeypatch.chdir(tmp_path)
    ct = _phantom_ct(tmp_path)
    other = tmp_path / "other.nii.gz"
    other.write_bytes(ct.read_bytes())
    link = tmp_path / "hard-link.nii.gz"
    os.link(ct, link)
    before = ct.read_bytes()
    args = [a.format(ct=ct, other=other, link=link) for a in argv]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "never overwrites an input" in err and "Traceback" not in err
    assert ct.read_bytes() == before
