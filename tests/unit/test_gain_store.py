"""The gain store: versions, atomic current link, rollback walking back."""

from __future__ import annotations

import dataclasses

import pytest

from rtctl.runtime.gain_store import GainStore, StoreError


def test_versions_activate_and_rollback(tmp_path, paper_gain):
    store = GainStore(tmp_path / "gains")
    assert store.current() is None and store.versions() == []
    a = store.add(paper_gain)
    b = store.add(dataclasses.replace(paper_gain, name="second"))
    c = store.add(dataclasses.replace(paper_gain, name="third"))
    assert (a, b, c) == (1, 2, 3)
    for v in (a, b, c):
        store.activate(v)
    assert store.current().version == 3
    assert store.rollback().version == 2
    assert store.rollback().version == 1
    with pytest.raises(StoreError, match="nothing to roll back to"):
        store.rollback()
    assert store.current().gain.sha256 == paper_gain.sha256
    assert not list((tmp_path / "gains").glob(".*"))  # no temp files left


def test_missing_version_is_named(tmp_path):
    with pytest.raises(StoreError, match="no version 7"):
        GainStore(tmp_path).load(7)
