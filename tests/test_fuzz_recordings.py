"""Recordings fuzzed (hydra_server.testing.fuzz_recordings): mutants of a real recording through
the reader and through hydra-replay in this process. The default run is a short seeded corpus
(every mutator, a few seconds); ``-m slow`` runs over 1000 (benchmarks/fuzz_readers.py prints the
same run's numbers, benchmarks/results/fuzz.md). Whatever a mutant is, the reader ends or raises
ValueError, and the command exits 0 or 2 with one error line naming the file, never a traceback.
"""

import random

import pytest

pytest.importorskip("foxglove", reason="recording needs foxglove-sdk (the [server] extra)")

from hydra_server.testing import fuzz
from hydra_server.testing import fuzz_recordings as fr


@pytest.fixture
def good(small_recording):
    return small_recording


def test_the_mutators_are_deterministic_and_do_what_they_name():
    data = bytes(range(256)) * 2
    cuts = list(fuzz.truncations(data, edge=10, middle=3))
    assert [len(m.data) for m in cuts] == [*range(10), 133, 256, 379, *range(502, 512)]
    a = [m.name for m in fuzz.byte_mutants(data, random.Random(3), 40, edge=4)]
    assert a == [m.name for m in fuzz.byte_mutants(data, random.Random(3), 40, edge=4)]
    assert {fuzz.kind(n) for n in a} == {"truncate", "flip", "insert", "delete", "overwrite"}
    (flip,) = fuzz.bit_flips(data, random.Random(0), 1)
    assert sum((x ^ y).bit_count() for x, y in zip(data, flip.data)) == 1
    doc = {"a": [1, 2], "b": {"c": "x"}}
    for m in fuzz.json_mutants(doc, random.Random(1), 60, deep=5000, big=100):
        assert m.name.startswith("json:") and isinstance(m.data, bytes)
    assert fuzz.nested_json(3) == b'{"x":[[[' and fuzz.nested_json(2, closed=True) == b'{"x":[[]]}'


def test_run_sorts_outcomes_and_keeps_crashes():
    def target(m):
        if m.name == "bad":
            raise ValueError("refused")
        if m.name == "bug":
            raise KeyError("oops")

    report = fuzz.run([fuzz.Mutant("ok", b""), fuzz.Mutant("bad", b""), fuzz.Mutant("bug", b"")], target)
    assert report.counts == {"ok": 1, "rejected": 1, "crash": 1} and report.cases == 3
    assert report.crashes[0][0] == "bug" and "KeyError" in report.crashes[0][1]


def test_a_short_corpus_finds_nothing(good):
    mutants = fr.corpus(good, seed=0, byte_cases=40, json_cases=30, edge=16)
    run = fr.run_corpus(good, mutants, every=8)
    assert run.cases >= 200 and run.command.cases >= 40
    assert not run.reader.crashes and not run.command.crashes, run.reader.crashes + run.command.crashes
    assert run.reader.counts["ok"] and run.reader.counts["rejected"]
    assert {k for k, _ in run.reader.kinds} >= {"zstd:truncate", "plain:flip", "special:deep_json",
                                                 "/hydra/plan_input:json:wrong"}


@pytest.mark.slow
def test_over_a_thousand_mutants_through_reader_and_command_within_the_memory_bound(good):
    mutants = fr.corpus(good, seed=1, byte_cases=300, json_cases=240, large=True)
    run = fr.run_corpus(good, mutants)
    assert run.cases >= 1000 and run.command.cases == run.cases
    assert not run.reader.crashes and not run.command.crashes, run.reader.crashes + run.command.crashes
    assert run.peak_rss - run.baseline_rss < fr.replay_memory_bound(), (run.baseline_rss, run.peak_rss)
