"""glibc malloc tuning (hydra_server.serving.malloc): freed activations stay mapped, so a
repeated allocation pattern stops page-faulting. Each case runs in a fresh process: the tuning is
process-wide and cannot be undone."""

import platform
import subprocess
import sys

import pytest

from hydra_server.serving.malloc import MallocTuning

_PATTERN = """
import resource, sys, threading
import torch
if sys.argv[1] == "tuned":
    from hydra_server.serving.malloc import tune_malloc
    assert tune_malloc() == {"mmap_threshold": 32 << 20, "trim_threshold": 1 << 30, "top_pad": 64 << 20}
def work():
    def step():  # a plan's shape of work: several MB-sized activations made, used and freed
        xs = [torch.ones(n) for n in (2 << 20, 1 << 20, 3 << 20, 512 << 10)]
        ys = [x * 2 for x in xs]
        del xs
        return sum(float(y[0]) for y in ys)
    for _ in range(3):
        step()
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        step()
    print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 20)
t = threading.Thread(target=work)  # a non-main arena, as on the model worker
t.start()
t.join()
"""


def _faults(mode: str) -> float:
    out = subprocess.run([sys.executable, "-c", _PATTERN, mode], check=True, capture_output=True, text=True,
                         timeout=120)
    return float(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_tuned_malloc_stops_refaulting_freed_activations():
    default, tuned = _faults("default"), _faults("tuned")
    # 16 MB made and freed per step is 4096 pages; the defaults re-fault a good part of them.
    assert default > 500 and tuned < default / 4, (default, tuned)


def test_tuning_values_are_validated():
    with pytest.raises(ValueError, match="mmap_threshold"):
        MallocTuning(mmap_threshold=64 << 20)  # glibc refuses more than 32 MiB
    with pytest.raises(ValueError, match="top_pad"):
        MallocTuning(top_pad=-1)
