"""The GIL is released: Python runs while calcify works, and two cases in a thread pool
run side by side."""

import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

import calcmesh


@pytest.fixture(scope="module")
def case():
    return calcmesh.phantom(seed=3, size=96, spacing=1.6)


def _one(p):
    return calcmesh.calcify(**p, threads=1, progress=False)


def _count_for(seconds: float) -> int:
    n, end = 0, time.perf_counter() + seconds
    while time.perf_counter() < end:
        n += 1
    return n


def test_python_code_runs_while_calcify_works(case):
    baseline = _count_for(0.5) / 0.5
    worker = threading.Thread(target=_one, args=(case,))
    t = time.perf_counter()
    worker.start()
    n = 0
    while worker.is_alive():
        n += 1
        time.perf_counter()
    rate = n / (time.perf_counter() - t)
    # with the GIL held the loop would stand still for the whole call (a few seconds)
    assert rate > 0.1 * baseline, f"{rate:.0f} loops/s while calcify ran, {baseline:.0f} loops/s before"


def test_a_thread_pool_of_two_cases_takes_below_1_6_times_one_case(case):
    cores = os.cpu_count() or 1
    if cores < 2:
        pytest.skip("one core: nothing can run in parallel")
    _one(case)  # warm-up (page cache, allocator)
    ratios = []
    for _ in range(3):  # best of three: a timing on a shared machine
        t = time.perf_counter()
        _one(case)
        single = time.perf_counter() - t
        t = time.perf_counter()
        with ThreadPoolExecutor(2) as pool:
            results = list(pool.map(_one, [case, case]))
        pair = time.perf_counter() - t
        assert all(r.report["success"] for r in results)
        ratios.append((pair / single, pair, single))
        if pair < 1.6 * single:
            return
    ratio, pair, single = min(ratios)
    load = os.getloadavg()[0]
    if load > cores:
        pytest.skip(f"the machine is busy (load {load:.1f} on {cores} cores): pair {pair:.2f} s, one {single:.2f} s")
    pytest.fail(f"two cases in parallel took {pair:.2f} s, one case {single:.2f} s ({ratio:.2f}x, above 1.6x)")
