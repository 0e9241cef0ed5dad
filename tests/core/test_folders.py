"""Folder kinds: a command never writes into a folder of another kind."""

from __future__ import annotations

import json

import pytest

from more.core.errors import MoreError
from more.core.folders import MARKER_NAME, check_folder, claim_folder, folder_kind, require_kind


def test_claim_marks_and_reclaims(tmp_path):
    out = claim_folder(tmp_path / "a" / "run", "run")
    assert json.loads((out / MARKER_NAME).read_text()) == {"kind": "run"}
    assert folder_kind(out) == "run"
    claim_folder(out, "run")  # the same kind again: resume
    with pytest.raises(MoreError, match=r"holds a training run .*not an episode dataset"):
        claim_folder(out, "dataset")


def test_legacy_contents_are_recognised(tmp_path):
    (tmp_path / "manifest.json").write_text("{}")
    assert folder_kind(tmp_path) == "dataset"
    with pytest.raises(MoreError, match="holds an episode dataset"):
        check_folder(tmp_path, "trials")
    check_folder(tmp_path, "dataset")
    assert not (tmp_path / MARKER_NAME).exists()  # checking writes nothing


def test_unmarked_foreign_folder_is_refused_unless_allowed(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(MoreError, match="not empty and holds no more output"):
        claim_folder(tmp_path, "capture")
    claim_folder(tmp_path, "capture", allow_unmarked=True)
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_bad_marker_and_files(tmp_path):
    (tmp_path / MARKER_NAME).write_text("{not json")
    with pytest.raises(MoreError, match="not valid JSON"):
        folder_kind(tmp_path)
    (tmp_path / MARKER_NAME).write_text('{"kind": "zoo"}')
    with pytest.raises(MoreError, match="unknown folder kind 'zoo'"):
        folder_kind(tmp_path)
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(MoreError, match="is a file"):
        check_folder(f, "run")


def test_require_kind_names_the_flag(tmp_path):
    claim_folder(tmp_path / "d", "dataset")
    require_kind(tmp_path / "d", "dataset", "--data")
    with pytest.raises(MoreError, match=r"--ckpt .* holds an episode dataset .*, not a train"):
        require_kind(tmp_path / "d", "run", "--ckpt")
