"""Atomic writes: the name holds the old version or the complete new one, never a part."""

from __future__ import annotations

import json
import os

import pytest

from ctrlbox import atomic


def test_write_json_replaces_the_file(tmp_path):
    path = tmp_path / "sub" / "curve.json"
    atomic.write_json(path, [1, 2])
    atomic.write_json(path, {"a": 3}, indent=1)
    assert json.loads(path.read_text()) == {"a": 3}
    assert sorted(p.name for p in path.parent.iterdir()) == ["curve.json"]


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "curve.json"
    atomic.write_json(path, [1, 2])

    def half_then_fail(p, data):
        with open(p, "wb") as f:
            f.write(data[: len(data) // 2])
        raise OSError("disk full")

    monkeypatch.setattr(atomic, "write_synced", half_then_fail)
    with pytest.raises(OSError, match="disk full"):
        atomic.write_json(path, list(range(1000)))
    assert json.loads(path.read_text()) == [1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["curve.json"]


def test_replace_folder_swaps_whole_folders_and_restores_on_a_failed_rename(tmp_path, monkeypatch):
    target, new = tmp_path / "ck", tmp_path / ".ck.tmp"
    target.mkdir()
    (target / "old.txt").write_text("old")
    new.mkdir()
    (new / "new.txt").write_text("new")
    real_replace = os.replace

    def refuse_the_new_one(src, dst):
        if str(src) == str(new):
            raise OSError("rename refused")
        real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "replace", refuse_the_new_one)
    with pytest.raises(OSError, match="rename refused"):
        atomic.replace_folder(new, target)
    assert [p.name for p in target.iterdir()] == ["old.txt"]  # the old folder is back
    monkeypatch.setattr(atomic.os, "replace", real_replace)
    atomic.replace_folder(new, target)
    assert [p.name for p in target.iterdir()] == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]  # no old or temporary folder
