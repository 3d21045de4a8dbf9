"""The gain store against what goes wrong: a gain that is refused, or verified but not
swapped in, leaves `current` and the history as they were; versions of any width; names
and stray files that are not the store's."""

from __future__ import annotations

import dataclasses
import json
import shutil
import string

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtctl.design import gains
from rtctl.runtime import control
from rtctl.runtime.daemon import Daemon
from rtctl.runtime.gain_store import GainStore

from ..conftest import PAPER_GAINS
from .conftest import make_rig


def store_state(store: GainStore) -> tuple:
    cur = store.current()
    return (store.versions(), cur.version if cur else None, store.history(),
            sorted(p.name for p in store.root.iterdir()))


def install(rig, text: str) -> dict:
    return control.call(rig.daemon.socket_path, {"cmd": "gains_install", "file": text,
                                                 "name": "hostile.json"}, timeout=120)


@pytest.fixture
def idle_rig(tmp_path):
    """Lockstep and never run: the server answers, the loop takes no command."""
    rig = make_rig(tmp_path, lockstep=True)
    yield rig
    rig.close()


def test_gain_without_certificate_is_refused_and_current_and_history_stay(idle_rig, tmp_path):
    store = idle_rig.daemon.store
    before = store_state(store)
    bare = json.dumps({"K": json.loads(PAPER_GAINS.read_text())["K"]})
    reply = install(idle_rig, bare)
    assert not reply["ok"] and "carry no certificate" in reply["error"], reply
    assert store_state(store) == before
    # And the next start, from the store alone, runs: its current gain is the certified one.
    idle_rig.close()
    again = Daemon(idle_rig.cfg, state_dir=tmp_path / "state", lockstep=True,
                   control_socket=tmp_path / "again.sock", realtime=False)
    try:
        stored, _ = again.installer.initial(None)
        assert stored.gain.sha256 == gains.load(PAPER_GAINS).sha256
    finally:
        again.close()


def test_verified_gain_whose_swap_is_refused_leaves_the_store_as_it_was(idle_rig):
    idle_rig.run(10)  # then the loop has stopped: a swap is refused
    store = idle_rig.daemon.store
    before = store_state(store)
    doc = json.loads(PAPER_GAINS.read_text())
    doc["name"] = "renamed"
    doc["sha256"] = gains.canonical_hash(doc)
    reply = install(idle_rig, json.dumps(doc))
    assert not reply["ok"] and "not swapped in, nothing changed" in reply["error"], reply
    assert store_state(store) == before


def test_versions_past_9999_are_read_sorted_and_current(tmp_path, paper_gain):
    store = GainStore(tmp_path / "gains")
    first = store.path_of(store.add(paper_gain))
    shutil.copy(first, store.root / first.name.replace("0001-", "9999-"))
    assert store.versions() == [1, 9999]
    v = store.add(dataclasses.replace(paper_gain, name="ten-thousand"))
    assert v == 10000 and store.path_of(v).name.startswith("10000-ten-thousand-")
    assert store.activate(v).version == 10000 and store.current().version == 10000
    w = store.add(dataclasses.replace(paper_gain, name="next"))
    assert w == 10001 and store.versions() == [1, 9999, 10000, 10001]
    assert len(list(store.root.glob("10000-*.json"))) == 1
    store.activate(w)
    assert store.rollback().version == 10000


names = st.text(alphabet=string.ascii_letters + string.digits + string.punctuation + " éλ",
                max_size=60)
stray = st.sampled_from(["notes.json", "12x-a.json", "-1-a.json", "0007.json", "current.bak",
                         ".0003.tmp", "00a-b.json", "README"])


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(existing=st.sets(st.integers(1, 123456), max_size=5), name=names,
       strays=st.lists(stray, max_size=4))
def test_any_versions_names_and_stray_files_leave_the_store_consistent(
        tmp_path_factory, paper_gain, existing, name, strays):
    store = GainStore(tmp_path_factory.mktemp("gains"))
    template = store.path_of(store.add(paper_gain))
    for v in existing:
        shutil.copy(template, store.root / f"{v:04d}-copy-{v}.json")
    for s in strays:
        (store.root / s).write_text("{}")
    expected = sorted({1, *existing})
    assert store.versions() == expected
    v = store.add(dataclasses.replace(paper_gain, name=name))
    assert v == expected[-1] + 1
    path = store.path_of(v)
    assert path.parent == store.root and path.name.startswith(f"{v:04d}-")
    assert store.activate(v).version == v and store.current().version == v
    assert store.load(v).gain.K.tolist() == paper_gain.K.tolist()
