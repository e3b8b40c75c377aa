"""Crash safety and concurrency of the store with real processes: a writer SIGKILLed at random moments
of a large commit, and readers in other processes while versions are committed.

Children are forked (the graph to commit is already in memory; no FAISS or BLAS runs in them). A
trial copies a closed, checkpointed base database holding small versions, lets a child commit a
~55 MB version (0.4-1 s here) and kills it at a uniformly random moment in 0..1.2x
the measured commit time. The database must then open, pass ``PRAGMA integrity_check``, list either
exactly the earlier versions or those plus the complete new one, and return every version exactly.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import random
import shutil
import signal
import time

import pytest
from graph_helpers import assert_same_graph, graph_digest, table_graph

from lego_graph import store
from lego_graph.synthetic import random_graph

FORK = mp.get_context("fork")
TRIALS = 20
BIG_NODES = 20_000  # x 512-d embeddings: a ~55 MB version


@pytest.fixture(scope="module")
def big():
    return random_graph(BIG_NODES, 8, 512, seed=11)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A closed database with three small versions (and a tag): ``(path, {id: graph})``."""
    path = tmp_path_factory.mktemp("crash") / "base.db"
    graphs = {}
    with store.open(path, create=True) as db:
        for scene, g in (("kitchen", table_graph()), ("kitchen", random_graph(300, 4, 32, model_id="small", seed=1)),
                         ("garden", random_graph(200, 3, 32, model_id="small", seed=2))):
            graphs[db.commit(scene, g, "small").id] = g
        db.tag(1, "first")
        db.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    return path, graphs


def _commit(path: str, graph, ready) -> None:
    """Child: open, signal, commit the big version."""
    database = store.open(path)
    ready.set()
    database.commit("kitchen", graph, "big one")
    database.close()


def test_sigkill_during_a_commit_leaves_earlier_versions_intact(tmp_path, base, big):
    base_path, graphs = base
    timing = tmp_path / "timing.db"
    shutil.copy(base_path, timing)
    with store.open(timing) as db:
        start = time.perf_counter()
        new_id = db.commit("kitchen", big, "big one").id
        commit_s = time.perf_counter() - start
    rng = random.Random(1234)
    outcomes = []
    for trial in range(TRIALS):
        path = tmp_path / f"trial{trial}.db"
        shutil.copy(base_path, path)
        ready = FORK.Event()
        child = FORK.Process(target=_commit, args=(str(path), big, ready))
        child.start()
        assert ready.wait(30), "the child did not start"
        time.sleep(rng.uniform(0, 1.2 * commit_s))
        os.kill(child.pid, signal.SIGKILL)
        child.join()
        with store.open(path) as db:
            assert db.integrity_check() == ["ok"], f"trial {trial}"
            ids = [v.id for v in db.versions()]
            assert ids in (sorted(graphs), sorted(graphs) + [new_id]), f"trial {trial}: versions {ids}"
            for vid, g in graphs.items():
                assert_same_graph(db.checkout(vid), g)
            assert db.resolve("first").id == 1
            if new_id in ids:
                assert_same_graph(db.checkout(new_id), big)
            outcomes.append(new_id in ids)
        path.unlink()
    assert outcomes.count(False) >= 3, f"only {outcomes.count(False)} of {TRIALS} kills landed inside a commit"


def _read_until(path: str, stop, expected: dict, results) -> None:
    """Child: read every visible version again and again; report what was seen, or the first error."""
    reads, counts = 0, set()
    try:
        with store.open(path) as db:
            while not stop.is_set():
                ids = [v.id for v in db.versions()]
                assert ids == sorted(expected)[: len(ids)], f"saw versions {ids}"
                counts.add(len(ids))
                for vid in ids:
                    assert graph_digest(db.checkout(vid)) == expected[vid], f"version {vid} read back different"
                    reads += 1
        results.put(("ok", reads, sorted(counts)))
    except Exception as exc:  # reported to the parent, which fails the test with it
        results.put(("error", repr(exc), []))


def test_readers_in_other_processes_see_only_committed_versions(tmp_path, base):
    base_path, graphs = base
    path = tmp_path / "shared.db"
    shutil.copy(base_path, path)
    new = [random_graph(6000, 6, 256, seed=20 + k) for k in range(3)]
    expected = {vid: graph_digest(g) for vid, g in graphs.items()}
    first_new = max(graphs) + 1
    expected.update({first_new + k: graph_digest(g) for k, g in enumerate(new)})
    stop, results = FORK.Event(), FORK.Queue()
    readers = [FORK.Process(target=_read_until, args=(str(path), stop, expected, results)) for _ in range(2)]
    for r in readers:
        r.start()
    time.sleep(0.5)
    with store.open(path) as db:
        for k, g in enumerate(new):
            assert db.commit("kitchen", g, f"concurrent {k}").id == first_new + k
            time.sleep(0.3)
    time.sleep(0.5)
    stop.set()
    reports = [results.get(timeout=60) for _ in readers]
    for r in readers:
        r.join(30)
    for status, reads, counts in reports:
        assert status == "ok", reads
        assert reads > 0 and len(counts) >= 2, f"a reader saw version counts {counts} only"
